# Ablation MC+SR: per-task critic heads, every task rewarded with the Flat column.
name: mc-sr
env:
  rewards:
    shared_reward: true
# The paper trains the ablation on a restricted curriculum: flat and climb up.
trainer:
  tasks: [flat, climb_up]
