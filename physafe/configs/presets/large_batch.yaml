# physafe's earlier large-batch settings (before issue 22): 64 environments x 64 steps =
# 4,096 samples per update, 4 minibatches of 1,024 x 4 epochs (16 gradient steps per
# update), learning rate 3e-4 annealed linearly to 0, log std initialised at -0.5.
# Under these settings the penalty first destabilises the policy (issue 13); kept as a
# preset because that the settings decide the paper's verdict is itself a finding.
ppo:
  num_envs: 64
  num_steps: 64
  num_minibatches: 4
  update_epochs: 4
  learning_rate: 3.0e-4
  anneal_lr: true
  init_log_std: -0.5
  vf_coef: 0.5
