# Reward shaping (a baseline, not the paper's method).
#
# Plain PPO on the tracking reward minus the same ReLU exceedance the physics-informed loss
# penalises, but measured on the visited state instead of predicted through a model:
#     r -= c * ReLU(|theta| / theta_max - 1)
# c = 2 makes the reward fall towards the limit faster than the tracking term rises (its
# slope at the limit is 1.43 per rad; the shaping's is c / theta_max = 3.8 per rad), so the
# best constant pitch in a 40 deg hold is the limit itself. No model, no lookahead.
name: reward_shaping
preset: sb3  # SB3's PPO defaults, the paper's setup (configs/presets/sb3.yaml);
             # --preset large_batch for physafe's earlier large-batch settings
compile: true  # torch.compile the RK4 of the environment (no lookahead here)
task:
  shaping_weight: 2.0  # c
safety:
  lam: 0.0             # the physics-informed penalty is off
