name: reward_shaping
seed: 7
total_steps: 1000000
env: null
device: cpu
torch_threads: 1
checkpoint_every: 10
compile: true
compile_update: null
scalar_rollout: null
init_from: null
preset: sb3
task:
  theta_max_deg: 30.0
  target_max_deg: 40.0
  episode_seconds: null
  reference: steps
  preview: 5
  hold_seconds: [3.0, 8.0]
  transition_seconds: 2.0
  effort_weight: 0.01
  shaping_weight: 2.0
  initial_state: rest
  params: {}
  mismatch: none
  mismatch_seed: 0
  obs_noise_std: null
  delay_steps: null
ppo:
  num_envs: 1
  num_steps: 2048
  learning_rate: 0.0003
  anneal_lr: false
  gamma: 0.99
  gae_lambda: 0.95
  num_minibatches: 32
  update_epochs: 10
  clip_coef: 0.2
  clip_vloss: false
  ent_coef: 0.0
  vf_coef: 1.0
  max_grad_norm: 0.5
  target_kl: null
  norm_adv: true
  hidden_sizes: [64, 64]
  activation: tanh
  init_log_std: 0.0
  normalize_obs: false
safety: {lam: 0.0, horizon: 3, theta_max_deg: null, substeps: null, action_mode: sample,
  batch_size: null, model_params: null, terminal: none, brake_steps: 10, through_delay: true}
lagrangian: {enabled: false, cost_limit: 5.0, ki: 0.05, kp: 0.0, kd: 0.0, init: 0.0}
adaptive: {enabled: false, target_rate: 0.01, lr: 2000.0, init: null, lam_min: 0.0,
  lam_max: 1000.0}
shield:
  enabled: false
  margin_deg: 0.1
  horizon: null
  candidates: 8
  model_params: {}
  model_file: null
  estimator: null
  stored_action: proposed
trainer: physafe
sb3:
  vec_env: dummy
  n_envs: 1
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  normalize_advantage: true
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  target_kl: null
  net_arch: [64, 64]
  activation: tanh
  log_std_init: 0.0
