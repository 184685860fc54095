#!/usr/bin/env bash
# More actors for a running train.sbatch job: one actor per task, each a job step that
# joins that job's cluster, found through its run folder.
#
#   CTS_RUN_DIR=runs/cts-moe sbatch --ntasks=8 --cpus-per-task=4 deploy/slurm/actors.sbatch
#
# CTS_RUN_DIR (required) is the training job's run folder, on a filesystem these nodes share
# with it: the router's address (slurm/cluster.json) and the credentials come from there.
# The actors are named <this job>-<task>, each with an identity of its own (issued at the
# start, from the run folder's CA: the router takes them within seconds, every service
# stays up); the learner's per-actor metrics show them, and when this job ends (scancel, its time limit) their slots go back to the pool. An actor
# step that dies is started again CTS_ACTOR_RESTARTS times (default 3). CTS_PROJECT and
# CTS_PYTHON as in train.sbatch.
#SBATCH --job-name=cts-moe-actors
#SBATCH --ntasks=2
#SBATCH --cpus-per-task=1
#SBATCH --open-mode=append
set -uo pipefail
if [ -z "${CTS_RUN_DIR:-}" ]; then
  echo "actors.sbatch: set CTS_RUN_DIR to the training job's run folder" >&2
  exit 2
fi
here="${CTS_PROJECT:-${SLURM_SUBMIT_DIR:-$PWD}}"
. "$here/deploy/slurm/steps.sh" || {
  echo "no deploy/slurm/steps.sh in $here: run sbatch in the checkout, or set CTS_PROJECT" >&2
  exit 2
}
slurm_cluster_init "$here"
if [ ! -f "$CTS_RUN_DIR/slurm/cluster.json" ]; then
  echo "actors.sbatch: $CTS_RUN_DIR/slurm/cluster.json is missing: is $CTS_RUN_DIR the run" \
    "folder of a train.sbatch job?" >&2
  exit 2
fi
echo "job $SLURM_JOB_ID: ${SLURM_NTASKS:?} actors for the cluster of $CTS_RUN_DIR"
# one identity each, issued at once: the router takes them in one reload
"$CTS_PYTHON" -m services.cluster.slurm identities "$SLURM_NTASKS" || exit 1
for i in $(seq 0 $((SLURM_NTASKS - 1))); do
  slurm_actor "$i" --exact -c "${SLURM_CPUS_PER_TASK:-1}"
done
slurm_watch_actors
