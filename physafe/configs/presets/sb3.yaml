# Stable-Baselines3's PPO defaults (stable_baselines3.PPO, MlpPolicy), the paper's setup,
# in physafe's own trainer: one environment, 2,048 steps per rollout, minibatches of 64
# (2048 / 32), 10 epochs, constant learning rate 3e-4, log std initialised at 0.
# What physafe already does as SB3 does (so not repeated here): advantage normalisation
# per minibatch, unclipped value loss, Adam eps 1e-5, orthogonal init (gains sqrt 2,
# 0.01 on the action mean, 1 on the value head; zero biases), separate [64, 64] tanh
# actor and critic, GAE 0.95, clip 0.2, gamma 0.99, ent 0, grad-norm clip 0.5.
# vf_coef: physafe's value loss is 0.5 * MSE, SB3's is MSE, so SB3's vf_coef 0.5 is
# physafe's 1.0 (the same loss). tests/test_presets.py reads SB3's defaults from SB3.
ppo:
  num_envs: 1
  num_steps: 2048
  num_minibatches: 32
  update_epochs: 10
  learning_rate: 3.0e-4
  anneal_lr: false
  init_log_std: 0.0
  vf_coef: 1.0
