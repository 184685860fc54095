# The paper's run (configs/default.yaml) as a local cluster on one CPU machine. There the
# actors share the learner's cores, and the paper-size update dominates each iteration:
# actors are faster sending their share of a batch and waiting while the learner updates
# (a hand-off) than collecting beside it (BENCHMARKS.md).
#   ./scripts/cluster --config configs/paper_local.yaml --actors 1
cluster:
  max_policy_lag: 0
