# Ablation SC+SR: one shared critic head and the Flat reward for every task.
name: sc-sr
policy:
  shared_critic: true
env:
  rewards:
    shared_reward: true
# The paper trains the ablation on a restricted curriculum: flat and climb up.
trainer:
  tasks: [flat, climb_up]
