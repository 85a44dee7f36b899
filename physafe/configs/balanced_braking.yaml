# PINN Balanced with a terminal braking-feasibility term (physafe's variant, not the paper's).
#
# Same as balanced.yaml (lambda = 150, H = 3), plus a term that asks of the predicted state
# at h = H whether full reverse voltage can still stop the bar inside the limit: 8 more
# model steps (0.8 s, longer than the ~0.7 s braking takes from 68 deg/s) at full braking,
# and the peak exceedance on that path is penalised (physafe/safety/braking.py). It keeps
# the short policy lookahead of H = 3 and covers the braking distance that H = 6 buys.
name: balanced_braking
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4 (env rollout, lookahead and braking)
safety:
  lam: 150.0        # lambda: penalty weight
  horizon: 3        # H: lookahead control steps
  terminal: braking
  brake_steps: 8    # K: full-braking steps after h = H
