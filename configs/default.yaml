# The paper's default run (every value is also the code default).
name: cts-moe
seed: 0
student_fraction: 0.15
env:
  num_envs: 64
  sim:
    dt: 0.005
    decimation: 4
    episode_length_s: 20.0
    solver_iterations: 10
    solver_ls_iterations: 20
  robot:
    kp: 28.0
    kd: 0.65
    action_scale: 0.25
    default_pose: [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5]
    spawn_height: 0.32
    latency_steps: 0
    joint_damping: [0.0, 0.0, 0.0]
    joint_friction: 0.0
    joint_armature: 0.01
  terrain:
    tile_size: 8.0
    platform_size: 2.0
    horizontal_scale: 0.02
    floor_depth: 1.0
    # Each terrain's difficulty range (level 0 to the last) is on its TerrainSpec
    # (sim/terrains.py); a run may set any of them, each for its own terrain (the evaluation
    # course's stairs pyramid, A+D, is built from descend's), e.g.
    #   difficulty: {ascend: [0.02, 0.15], descend: [0.02, 0.15], gap: [0.05, 0.3]}
    step_width: 0.3
    obstacle_spacing: 2.0
    rough_frequency: [18.0, 40.0]
    rough_cell: 0.1
  commands:
    velocity_vx: [-1.0, 1.0]
    velocity_vy: [-0.5, 0.5]
    velocity_wz: [-0.8, 0.8]
    point_vx: [0.0, 1.0]
    heading_stiffness: 0.5
    resample_interval_s: 10.0
    waypoint_radius: 0.2
  observations:
    history_length: 10
    ang_vel_scale: 0.25
    dof_pos_scale: 1.0
    dof_vel_scale: 0.05
    heightmap_offset: 0.5
    heightmap_scale: 5.0
    heightmap_clip: 1.0
    depth:
      width: 64
      height: 48
      hfov_deg: 87.0
      pitch_deg: 30.0
      position: [0.27, 0.0, 0.03]
      near: 0.05
      far: 2.0
      update_interval: 5
    noise_teacher:
      enabled: false
      ang_vel: 0.2
      gravity: 0.05
      dof_pos: 0.01
      dof_vel: 1.5
      heightmap: 0.1
      depth: 0.0
      depth_dropout: 0.0
    noise_student:
      enabled: false
      ang_vel: 0.2
      gravity: 0.05
      dof_pos: 0.01
      dof_vel: 1.5
      heightmap: 0.1
      depth: 0.0
      depth_dropout: 0.0
  rewards:
    # The paper's table 'MTRL Reward Weights by Terrain Task' is the reward registry
    # (sim/reward_terms.py); `python -m sim.reward_terms` prints its entries as they go under
    # `terms:`. A run
    # may set any task's weight or any parameter of a term, and keeps the rest, e.g.
    #   terms:
    #     collision: {weights: {gap: -2.0}, params: {threshold: 0.5}}
    shared_reward: false
    scale_by_dt: true
    # legged_gym's only_positive_rewards: each step's sum of every term but termination is
    # clipped at 0, so that ending an episode never pays more than living through it
    only_positive_rewards: true
  termination:
    contact_force: 1.0
    # legged_gym's rule: trunk contact ends an episode, hip and thigh contacts are only
    # penalised (collision term); true ends on hip or thigh contact as well
    leg_contact_ends: false
    max_tilt_deg: 60.0
    fall_depth: 0.5
  domain_rand:
    enabled: false
    friction: [0.5, 1.25]
    added_mass: [-1.0, 3.0]
    com_offset: [-0.03, 0.03]
    kp_scale: [0.9, 1.1]
    kd_scale: [0.9, 1.1]
    motor_strength: [0.9, 1.1]
    latency_steps: [0, 4]
    push_interval_s: 8.0
    push_velocity: 0.5
# Networks (the paper's network table).
policy:
  latent_dim: 32
  activation: elu
  privileged_hidden: [512, 256]
  privileged_out: 32
  heightmap_hidden: [512, 256]
  heightmap_out: 128
  history_hidden: [512, 256]
  history_out: 32
  depth_channels: [16, 32, 64]
  depth_out: 128
  gru_hidden: 256
  blind: false
  router_hidden: [512, 256]
  num_experts: 6
  expert_hidden: [512, 256, 128]
  init_std: 1.0
  critic_hidden: [512, 256, 128]
  shared_critic: false
# PPO, MoE auxiliary losses and distillation (the paper's hyperparameter table).
algorithm:
  clip: 0.2
  learning_rate: 0.001
  schedule: adaptive
  desired_kl: 0.01
  gamma: 0.99
  lam: 0.95
  num_epochs: 5
  num_mini_batches: 4
  value_coef: 1.0
  entropy_coef: 0.005
  max_grad_norm: 1.0
  huber_delta: 1.0
  popart_beta: 0.05
  router_entropy_coef: 0.0005
  balance_coef: 0.002
  logit_coef: 1.0e-05
  behavior_coef: 1.0
  distill_learning_rate: 0.001
  distill_epochs: 1
  distill_mini_batches: 1
# The in-process trainer.
trainer:
  device: cpu
  # tasks: every training task of common/tasks.py unless a run names some, e.g. [flat]
  max_initial_level: 0
  torch_threads: 0
  steps_per_env: 24
  iterations: 1500
  save_interval: 50
  keep_checkpoints: 5
  log_dir: runs
# The distributed services.
cluster:
  router: tls/127.0.0.1:7447  # tcp/... for services started with --insecure
  max_message_bytes: 67108864  # also the learner's and curriculum's Zenoh limit
  learner_batch_env_steps: 1536
  max_policy_lag: 4
  chunks_ahead: 1  # per actor, beyond its share of a batch (services/actor/pacing.py)
  learner_queue_bytes: 1073741824  # rollout bytes that may wait for the learner
  max_slots: 8192  # the curriculum's slot pool never grows beyond this
  pool_slots: null  # its layout (null: all of max_slots); a released slot beyond it starts afresh
  max_actors: 1024  # actor ids holding slots at once (each leases <= env.num_envs)
  # bounds of a rollout chunk's values where the env bounds nothing itself
  max_abs_reward: 10000.0
  max_abs_policy_output: 10000.0
  min_log_prob: -10000.0
  max_contact_force: 1000000.0  # N
  curriculum_state: curriculum_state.json
  drop_log_s: 60.0
  metrics_port_learner: 9100
  metrics_port_curriculum: 9101
  metrics_port_actor: 9102
