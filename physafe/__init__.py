"""physafe: safe reinforcement learning with physics-informed safety penalties."""

import gymnasium as _gym

__version__ = "0.1.0"

_ENV_ID = "physafe/Aero2Tracking-v0"
if _ENV_ID not in _gym.registry:
    _gym.register(
        id=_ENV_ID,
        entry_point="physafe.envs.aero2:Aero2TrackingEnv",
        vector_entry_point="physafe.envs.batched:Aero2VectorEnv",
    )


def load_policy(run_dir, deterministic: bool = True):
    """The trained policy of a run directory as a callable obs -> action."""
    from physafe.evaluation.policy import load_policy as _load

    return _load(run_dir, deterministic)
