"""Aero 2 tracking environments: task definition, Gymnasium env, batched torch env."""

from physafe.envs.aero2 import Aero2TrackingEnv
from physafe.envs.batched import Aero2VectorEnv, BatchedAero2Env
from physafe.envs.reference import EVAL_PROFILE_DEG, REFERENCE_KINDS, generate_reference
from physafe.envs.task import Aero2Task, make_task, observe, safety_cost, tracking_reward

ENV_ID = "physafe/Aero2Tracking-v0"

__all__ = ["Aero2TrackingEnv", "BatchedAero2Env", "Aero2VectorEnv", "Aero2Task", "make_task",
           "observe", "tracking_reward", "safety_cost", "generate_reference",
           "EVAL_PROFILE_DEG", "REFERENCE_KINDS", "ENV_ID"]
