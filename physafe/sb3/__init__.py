"""The physics-informed safety penalty inside Stable-Baselines3 (``pip install physafe[sb3]``).

``PhysafePPO`` is SB3's PPO with ``lam * L_Safety`` from :class:`physafe.safety.SafetyLookahead`
in its actor loss (see :mod:`physafe.sb3.ppo`); :func:`make_aero2_vec_env` builds the Aero 2
as an SB3 VecEnv (DummyVecEnv, SubprocVecEnv, or physafe's batched env through
:class:`BatchedVecEnv`).
"""

from physafe.sb3.envs import (
    BatchedVecEnv,
    PrivilegedStateRecorder,
    ReferenceWindowInfo,
    make_aero2_vec_env,
)
from physafe.sb3.ppo import PhysafePPO, SafetyRolloutBuffer, SB3ActorView

__all__ = ["PhysafePPO", "SafetyRolloutBuffer", "SB3ActorView", "BatchedVecEnv",
           "PrivilegedStateRecorder", "ReferenceWindowInfo", "make_aero2_vec_env"]
