# PINN Balanced with a 1 s lookahead (physafe's extension, not the paper's).
#
# Same as balanced.yaml (lambda = 150) but with H = 10 control steps (1.0 s): longer than
# the ~0.7 s the bar needs to stop from 68 deg/s at full reverse voltage (physics note), so
# the whole braking manoeuvre lies inside the lookahead. With balanced (H = 3) and
# balanced_h6 (H = 6) it is issue 22's horizon study; each lookahead step costs one more
# RK4 unroll (5 micro-steps) in every minibatch step.
name: balanced_h10
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4 (env rollout and lookahead)
safety:
  lam: 150.0    # lambda: penalty weight
  horizon: 10   # H: lookahead control steps (1.0 s)
