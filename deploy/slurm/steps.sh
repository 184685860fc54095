# The job steps of train.sbatch and actors.sbatch: started, watched and stopped here.
# Sourced by both (bash); each service runs as ``srun ... python -m services.cluster.slurm
# step ROLE``, which becomes the service.
#
# Steps are stopped with one SIGINT to their srun: with -X (--disable-status) srun passes
# it on to the service, which stops as on SIGTERM (the learner writes a checkpoint, the
# curriculum service saves its levels). A SIGTERM to srun would SIGKILL the step instead.
# Every step takes --mem=0 (the job's memory on its node, taking none from other steps),
# and all but the learner --gres=none (no GPU of the job's).

declare -A step_pids=()  # name -> pid of its srun (router, learner, curriculum)
actor_pids=()            # pids of the actors' restart loops
stopping=""
SRUN=(srun -X -N 1 -n 1 --mem=0 --open-mode=append)

# Where the project and the run are; exports what the steps read; sets the traps.
slurm_cluster_init() {
  local submit="${SLURM_SUBMIT_DIR:-$PWD}"
  CTS_PROJECT="$(cd "$submit" && cd "$1" && pwd)" || exit 2
  export CTS_PROJECT
  export CTS_PYTHON="${CTS_PYTHON:-$CTS_PROJECT/.venv/bin/python}"
  # relative paths are from where sbatch ran
  case "${CTS_RUN_DIR:-/}" in /*) ;; *) export CTS_RUN_DIR="$submit/$CTS_RUN_DIR" ;; esac
  case "${CTS_CONFIG:-/}" in /*) ;; *) export CTS_CONFIG="$submit/$CTS_CONFIG" ;; esac
  cd "$CTS_PROJECT" || exit 2
  if [ ! -x "$CTS_PYTHON" ]; then
    echo "cts-moe job: no Python at $CTS_PYTHON (run ./scripts/install in $CTS_PROJECT, or" \
      "set CTS_PYTHON)" >&2
    exit 2
  fi
  if [ -z "${CTS_RUN_DIR:-}" ]; then
    name="$("$CTS_PYTHON" -m services.cluster.slurm run-name)" || exit 2
    CTS_RUN_DIR="$CTS_PROJECT/runs/$name"
  fi
  export CTS_RUN_DIR
  export CTS_ACTOR_RESTARTS="${CTS_ACTOR_RESTARTS:-3}"
  slurm_logs="$CTS_RUN_DIR/logs"
  mkdir -p "$slurm_logs" "$CTS_RUN_DIR/slurm" || exit 2
  slurm_stop_file="$CTS_RUN_DIR/slurm/.stopping-$SLURM_JOB_ID"
  # what an earlier run of this job id left (a requeue after a lost node): the learner's
  # discovery file would let actors start before the learner's step
  rm -f "$slurm_stop_file" "$CTS_RUN_DIR/slurm/targets/$SLURM_JOB_ID-"*.json
  trap 'slurm_time_limit' USR1
  trap 'echo "job $SLURM_JOB_ID: stopping"; slurm_stop_all; exit 143' TERM
  trap 'slurm_stop_all; exit 130' INT
}

slurm_head_node() {
  scontrol show hostnames "${SLURM_JOB_NODELIST_HET_GROUP_0:-$SLURM_JOB_NODELIST}" | head -n 1
}

# slurm_start NAME SRUN_OPTION... -- ROLE: one service as a background job step.
slurm_start() {
  local name="$1"
  shift
  local opts=()
  while [ "$1" != "--" ]; do opts+=("$1"); shift; done
  "${SRUN[@]}" "${opts[@]}" -o "$slurm_logs/slurm-$SLURM_JOB_ID-$name.log" \
    "$CTS_PYTHON" -m services.cluster.slurm step "$2" &
  step_pids[$name]=$!
}

# Wait until the learner's step has started its service (it writes its discovery file just
# before), so that actor steps cannot take the cores it was placed on.
slurm_wait_learner() {
  local target="$CTS_RUN_DIR/slurm/targets/$SLURM_JOB_ID-learner.json"
  while [ ! -e "$target" ]; do
    if ! kill -0 "${step_pids[learner]}" 2>/dev/null; then
      return 0  # its step ended: slurm_watch says so
    fi
    sleep 1 &
    wait $!
  done
}

# slurm_actor INDEX SRUN_OPTION...: actor INDEX as a job step, started again when its step
# dies (CTS_ACTOR_RESTARTS times; then the job goes on without it).
slurm_actor() {
  local i="$1"
  shift
  (
    trap - USR1 TERM INT
    restarts=0
    while [ ! -e "$slurm_stop_file" ]; do
      "${SRUN[@]}" --gres=none "$@" -o "$slurm_logs/slurm-$SLURM_JOB_ID-actor-$i.log" \
        "$CTS_PYTHON" -m services.cluster.slurm step actor --index "$i"
      rc=$?
      [ -e "$slurm_stop_file" ] && exit 0
      if [ "$restarts" -ge "$CTS_ACTOR_RESTARTS" ]; then
        echo "actor $i: its step exited with code $rc after $restarts restarts; the job" \
          "goes on without it (log: $slurm_logs/slurm-$SLURM_JOB_ID-actor-$i.log)" >&2
        exit 1
      fi
      restarts=$((restarts + 1))
      echo "actor $i: its step exited with code $rc; starting it again" \
        "($restarts of $CTS_ACTOR_RESTARTS)" >&2
      sleep 5
    done
  ) &
  actor_pids+=($!)
}

# Wait up to $1 s for every pid after it to end; then SIGKILL what is left (and the
# children of what is left: an actor loop's srun).
slurm_wait_all() {
  local wait_s="$1" pid live
  shift
  for _ in $(seq $((wait_s * 5))); do
    live=0
    for pid in "$@"; do kill -0 "$pid" 2>/dev/null && live=1; done
    [ "$live" -eq 0 ] && return 0
    sleep 0.2
  done
  for pid in "$@"; do
    pkill -KILL -P "$pid" 2>/dev/null
    kill -KILL "$pid" 2>/dev/null
  done
}

# Stop every step in order: the actors, the learner (it writes a checkpoint), the
# curriculum service (it saves its levels), the router; at most about 100 s in all.
slurm_stop_all() {
  [ -n "$stopping" ] && return 0
  stopping=1
  touch "$slurm_stop_file"
  rm -f "$CTS_RUN_DIR/slurm/targets/$SLURM_JOB_ID-"*.json
  local pid name
  for pid in ${actor_pids[@]+"${actor_pids[@]}"}; do pkill -INT -P "$pid" 2>/dev/null; done
  [ "${#actor_pids[@]}" -gt 0 ] && slurm_wait_all 20 "${actor_pids[@]}"
  for name in learner curriculum router; do
    pid="${step_pids[$name]:-}"
    [ -z "$pid" ] && continue
    kill -INT "$pid" 2>/dev/null
    slurm_wait_all "$([ "$name" = learner ] && echo 50 || echo 15)" "$pid"
  done
  rm -f "$slurm_stop_file"
}

# On the time-limit warning (--signal=B:USR1@...): stop in order, then requeue the job
# (unless it was submitted with --no-requeue), so that it goes on in its next allocation.
slurm_time_limit() {
  echo "job $SLURM_JOB_ID: time limit near; stopping the cluster in order"
  slurm_stop_all
  if [[ "$(scontrol show job "$SLURM_JOB_ID" -o)" == *Requeue=1* ]]; then
    echo "job $SLURM_JOB_ID: requeueing it; it resumes from the checkpoint just written"
    scontrol requeue "$SLURM_JOB_ID" && exit 0
  fi
  echo "job $SLURM_JOB_ID: stopped at its time limit, not requeued (submitted with" \
    "--no-requeue?); submit it again with the same CTS_RUN_DIR to go on" >&2
  exit 1
}

slurm_live_actors() {
  local n=0 pid
  for pid in ${actor_pids[@]+"${actor_pids[@]}"}; do
    kill -0 "$pid" 2>/dev/null && n=$((n + 1))
  done
  echo "$n"
}

# The training job's watch: ends the job when the router, the learner or the curriculum
# service ends, and says when actors are gone for good.
slurm_watch() {
  local reported="${#actor_pids[@]}" name rc live
  while :; do
    sleep 2 &
    wait $!
    for name in learner router curriculum; do
      kill -0 "${step_pids[$name]}" 2>/dev/null && continue
      wait "${step_pids[$name]}"
      rc=$?
      if [ "$name" = learner ] && [ "$rc" -eq 0 ] && "$CTS_PYTHON" -m services.cluster.slurm complete; then
        echo "job $SLURM_JOB_ID: the run is complete; stopping the job"
        slurm_stop_all
        exit 0
      fi
      echo "job $SLURM_JOB_ID: the $name step exited with code $rc, so the job ends (log:" \
        "$slurm_logs/slurm-$SLURM_JOB_ID-$name.log). To resume from the last checkpoint," \
        "requeue it (scontrol requeue $SLURM_JOB_ID, while Slurm still holds the job) or" \
        "submit it again with the same CTS_RUN_DIR" >&2
      slurm_stop_all
      exit 1
    done
    live="$(slurm_live_actors)"
    if [ "$live" -lt "$reported" ]; then
      echo "job $SLURM_JOB_ID: $live of ${#actor_pids[@]} actors left" >&2
      reported="$live"
    fi
  done
}

# The actor job's watch: ends when its last actor is gone for good.
slurm_watch_actors() {
  while [ "$(slurm_live_actors)" -gt 0 ]; do
    sleep 2 &
    wait $!
  done
  echo "job $SLURM_JOB_ID: no actor left" >&2
  slurm_stop_all
  exit 1
}
