# PINN Balanced (paper: lambda = 150).
#
# PPO with the physics-informed safety penalty at the weight that balances tracking
# against safety. The task is the paper's: safety limit theta_max = 30 deg, step targets
# up to +/-40 deg (beyond the limit), lookahead horizon H = 3.
#
# Only keys that differ from the defaults (physafe/experiments/config.py) are set here,
# plus the safety block; everything else is the default.
name: balanced
compile: true  # torch.compile the RK4 (3x faster training; eager fallback)
safety:
  lam: 150.0    # lambda: penalty weight
  horizon: 3    # H: lookahead control steps
