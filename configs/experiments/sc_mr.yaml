# Ablation SC+MR: one shared critic head, per-task rewards.
name: sc-mr
policy:
  shared_critic: true
# The paper trains the ablation on a restricted curriculum: flat and climb up.
trainer:
  tasks: [flat, climb_up]
