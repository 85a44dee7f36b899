# PPO-Lagrangian (a baseline from constrained RL, not the paper's method).
#
# Plain PPO on the tracking reward, plus a cost critic and a Lagrange multiplier lambda:
# the policy steps on (A_r - lambda A_c) / (1 + lambda), and lambda rises while the measured
# mean episode cost (steps with |pitch| > 30 deg per 30 s episode) exceeds the cost limit d
# and falls back towards 0 below it (physafe/ppo/lagrangian.py). No model, no lookahead.
# Same task, network and PPO settings as the paper's configurations.
name: ppo_lagrangian
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4 of the environment (no lookahead here)
safety:
  lam: 0.0        # the physics-informed penalty is off
lagrangian:
  enabled: true
  cost_limit: 5.0 # d: at most 5 of an episode's 300 steps beyond the limit (1.7 %)
  ki: 0.02        # lambda <- max(0, lambda + ki * (J_c - d)) after each rollout that
                  # ends episodes (classic Lagrangian; kp = kd = 0)
