#!/usr/bin/env bash
# The training cluster as one Slurm batch job: the Zenoh router, the learner and the
# curriculum service on the job's first node, and one actor per remaining task, each a
# job step (srun) of its own.
#
#   sbatch --ntasks=5 --cpus-per-task=4 deploy/slurm/train.sbatch          # 4 actors
#   sbatch --nodes=3 --ntasks=9 --cpus-per-task=8 --gres=gpu:1 deploy/slurm/train.sbatch
#   CTS_CONFIG=configs/compact_cpu.yaml sbatch --ntasks=3 deploy/slurm/train.sbatch
#
# Tasks: the first is the learner's (its --cpus-per-task cores are its torch threads; with
# --gres=gpu it updates on the GPU), every other one an actor with as many cores. The router
# and the curriculum service share the learner's node and cores (srun --overlap); they
# need little. A heterogeneous job works too: its first component runs the router, the
# learner and the curriculum service, its second the actors, one per task:
#   sbatch --ntasks=1 --cpus-per-task=8 --gres=gpu:1 : --ntasks=8 --cpus-per-task=4 \
#       deploy/slurm/train.sbatch
#
# Environment (sbatch passes the submitting shell's environment on):
#   CTS_PROJECT        the checkout, on every node (default: the folder sbatch ran in)
#   CTS_PYTHON         its Python (default $CTS_PROJECT/.venv/bin/python, which
#                      ./scripts/install makes; for a GPU learner, CTS_LOCK=
#                      requirements/gpu.lock ./scripts/install: torch's CUDA build)
#   CTS_CONFIG         YAML overrides of the paper's run (default: none, the paper's run);
#                      relative paths here are from where sbatch ran
#   CTS_RUN_DIR        the run folder, on a filesystem every node shares: checkpoints,
#                      curriculum state, credentials, logs, metrics targets (default
#                      $CTS_PROJECT/runs/<the config's name>)
#   CTS_ROUTER_PORT    the router's port on the first node (default: one free there;
#                      <run>/slurm/cluster.json holds the router's address)
#   CTS_ITERATIONS     train until this iteration (default: the config's)
#   CTS_ACTOR_RESTARTS how often an actor step that dies is started again (default 3;
#                      then the job goes on with fewer actors and says so)
#   CTS_INSECURE=1     plain TCP, no credentials (a trusted network only)
#
# On the time limit: Slurm signals the job 5 min before (--signal below) and the job stops
# its steps in order (the actors; the learner, which writes a checkpoint; the curriculum
# service, which saves its levels; the router), then requeues itself (unless submitted
# with --no-requeue, or the site sets JobRequeue=0) and goes on from there in its next
# allocation. A job requeued by hand (scontrol requeue) or preempted resumes the same way;
# Slurm holds a requeued job for about 2 minutes (its cred_expire) before it starts again.
# A learner, router or curriculum step that dies ends the job with a message naming it;
# requeue the job (or submit it again with the same CTS_RUN_DIR) to resume from the last
# checkpoint. When the learner has done the run's iterations the job ends.
# Logs: <run>/logs/slurm-<job>-<step>.log, and this script's own in slurm-<job>.out.
#SBATCH --job-name=cts-moe
#SBATCH --ntasks=3
#SBATCH --cpus-per-task=1
#SBATCH --signal=B:USR1@300
#SBATCH --open-mode=append
set -uo pipefail
here="${CTS_PROJECT:-${SLURM_SUBMIT_DIR:-$PWD}}"
. "$here/deploy/slurm/steps.sh" || {
  echo "no deploy/slurm/steps.sh in $here: run sbatch in the checkout, or set CTS_PROJECT" >&2
  exit 2
}
slurm_cluster_init "$here"

if [ -n "${SLURM_HET_SIZE:-}" ]; then
  head_group=(--het-group=0)
  actor_group=(--het-group=1)
  actors="${SLURM_NTASKS_HET_GROUP_1:?a heterogeneous job needs a second component}"
  head_cpus="${SLURM_CPUS_PER_TASK_HET_GROUP_0:-1}"
  actor_cpus="${SLURM_CPUS_PER_TASK_HET_GROUP_1:-1}"
else
  head_group=()
  actor_group=()
  actors=$(( ${SLURM_NTASKS:?} - 1 ))
  head_cpus="${SLURM_CPUS_PER_TASK:-1}"
  actor_cpus="$head_cpus"
fi
if [ "$actors" -lt 1 ]; then
  echo "train.sbatch: no task for an actor: the first task is the learner's, so ask for at" \
    "least 2 (--ntasks)" >&2
  exit 2
fi

"$CTS_PYTHON" -m services.cluster.slurm prepare || exit 1
"$CTS_PYTHON" -m services.cluster.slurm identities "$actors" || exit 1
head="$(slurm_head_node)"
echo "job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}): router, learner and curriculum" \
  "on $head ($head_cpus cores), $actors actors ($actor_cpus cores each)"

# the learner's step first, so that no actor step takes the cores it is placed on
slurm_start router ${head_group[@]+"${head_group[@]}"} -w "$head" --overlap -c 1 \
  --gres=none -- router
slurm_start learner ${head_group[@]+"${head_group[@]}"} -w "$head" --exact \
  -c "$head_cpus" -- learner
slurm_start curriculum ${head_group[@]+"${head_group[@]}"} -w "$head" --overlap -c 1 \
  --gres=none -- curriculum
slurm_wait_learner
for i in $(seq 0 $((actors - 1))); do
  slurm_actor "$i" ${actor_group[@]+"${actor_group[@]}"} --exact -c "$actor_cpus"
done
slurm_watch
