# Ablation MC+MR: multi-critic, multi-reward (the default critic and reward setup).
name: mc-mr
# The paper trains the ablation on a restricted curriculum: flat and climb up.
trainer:
  tasks: [flat, climb_up]
