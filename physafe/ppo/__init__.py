"""PPO for continuous actions with an optional auxiliary actor loss (plant-agnostic)."""

from physafe.ppo.buffer import RolloutBuffer
from physafe.ppo.lagrangian import LagrangeMultiplier, combined_advantage
from physafe.ppo.policy import ActorCritic
from physafe.ppo.ppo import NonFiniteLossError, PPOHyperparameters, ppo_update

__all__ = ["ActorCritic", "RolloutBuffer", "PPOHyperparameters", "ppo_update",
           "NonFiniteLossError", "LagrangeMultiplier", "combined_advantage"]
