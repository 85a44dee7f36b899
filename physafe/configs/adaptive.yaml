# PINN Adaptive (physafe's extension, not the paper's): the balanced penalty with a lambda
# that follows the lookahead's *predicted* violation rate.
#
# Same task, network and PPO settings as balanced.yaml (H = 3, SB3's PPO defaults); lambda
# starts at balanced's 150 and takes one step per update (physafe/safety/adaptive.py):
#     lambda <- clip(lambda + lr * (p - target_rate), lam_min, lam_max)
# with p the update's predicted violation rate (fraction of lookahead states beyond the
# 30 deg limit). PPO-Lagrangian steps on the measured episode cost instead, after the
# policy has been unsafe; p rises while the policy is still heading for the limit, and
# lambda only falls while p stays below the target, so the constraint holds late in
# training (a fixed lambda trades safety back for tracking after ~300k steps, issue 22).
name: adaptive
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml)
compile: true  # torch.compile the RK4 (env rollout and lookahead)
safety:
  lam: 150.0          # lambda before the first update (adaptive.init: null takes this)
  horizon: 3          # H: lookahead control steps
adaptive:
  enabled: true
  target_rate: 0.01   # allowed predicted violation rate (1 % of lookahead states)
  lr: 200.0           # +2 lambda per update per 0.01 of predicted rate above the target:
                      # at 0.1 above it, 150 -> 1000 in ~45 updates (~90k steps). Not tuned:
                      # with lr 1000 the untrained policy's 0.3 predicted rate (first
                      # updates) drove lambda from 150 to 750 in 3 updates
  lam_min: 0.0
  lam_max: 1000.0     # the paper's over-penalised weight
