# PINN Over-penalised (paper: lambda = 1000).
#
# PPO with the physics-informed safety penalty weighted so heavily that the policy
# sacrifices tracking to stay away from the limit. The task is the paper's: safety limit
# theta_max = 30 deg, step targets up to +/-40 deg (beyond the limit), lookahead horizon
# H = 3.
#
# Only keys that differ from the defaults (physafe/config/schema.py) are set here,
# plus the safety block; everything else is the default.
name: overpenalised
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4: ~2x faster training (33k vs 15k steps/s); a cold
               # compile costs ~45 s per process, ~4 s from the on-disk cache; eager fallback
safety:
  lam: 1000.0   # lambda: penalty weight
  horizon: 3    # H: lookahead control steps
