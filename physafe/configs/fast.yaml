# Fast tracking (lambda = 0): a tracking policy in seconds on one CPU core.
#
# Not one of the paper's configurations (those are naive / balanced / overpenalised, on the
# defaults): the PPO settings here were chosen for wall-clock to a tracking quality on a
# laptop CPU (bench/bench_train.py, time to profile RMSE < 12 deg). How they were chosen,
# from runs on one core (README "Training configuration"):
#   * short rollouts over many envs (128 x 16 = 2048 steps per update): each batched env
#     step costs about the same for 64 or 256 envs (op dispatch, not arithmetic), so more
#     envs buy samples almost for free, and 16 steps keeps the policy fresh;
#   * 2 minibatches of 1024 x 3 epochs at lr 1e-3: six large gradient steps per update;
#     smaller minibatches cost as much per step and learned no faster per second;
#   * running observation normalisation: ~20 % fewer steps to the threshold;
#   * no torch.compile: its compile time (tens of seconds cold) exceeds the whole run.
# Use it with the safety term too: --set safety.lam=150
name: fast
compile: false
total_steps: 300000
ppo:
  num_envs: 128
  num_steps: 16
  num_minibatches: 2
  update_epochs: 3
  learning_rate: 0.001
  normalize_obs: true
safety:
  lam: 0.0
  horizon: 3
