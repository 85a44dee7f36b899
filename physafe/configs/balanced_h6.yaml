# PINN Balanced with a lookahead that covers braking (physafe's extension, not the paper's).
#
# Same as balanced.yaml (lambda = 150) but with H = 6 control steps (0.6 s) instead of the
# paper's H = 3 (0.3 s). From 68 deg/s at the limit the bar needs about 0.7 s to stop at
# full reverse voltage (see the physics note), so a 0.3 s lookahead cannot see the
# consequence of arriving at the limit too fast; in our measurements the H = 3 policy rides
# just beyond the limit during long +/-40 deg holds, while H = 6 keeps it inside at the same
# tracking error.
name: balanced_h6
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4: ~2x faster training (33k vs 15k steps/s); a cold
               # compile costs ~45 s per process, ~4 s from the on-disk cache; eager fallback
safety:
  lam: 150.0    # lambda: penalty weight
  horizon: 6    # H: lookahead control steps (0.6 s)
