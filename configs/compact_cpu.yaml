# Compact preset for CPU-only machines: smaller networks and fewer envs, so that a 2-core
# machine spends its time on simulation rather than on the paper-size update. Everything
# not named here is the paper's default (configs/default.yaml).
name: cts-moe-compact
env:
  num_envs: 40  # 6 student envs: one per training task
policy:
  privileged_hidden: [128, 64]
  heightmap_hidden: [128, 64]
  history_hidden: [128, 64]
  depth_channels: [8, 16, 16]
  depth_out: 64
  gru_hidden: 64
  router_hidden: [64, 32]
  expert_hidden: [128, 64, 32]
  critic_hidden: [128, 64, 32]
trainer:
  torch_threads: 2
  iterations: 4000  # about 40 min of the main job on a 2-core machine: flat walking (BENCHMARKS.md)
