"""The runtime safety shield: certify or correct any controller's action on the model.

``SafetyFilter`` (the filter object, :mod:`physafe.shield.filter`), its backup controller
(:mod:`physafe.shield.backup`), the Gymnasium wrappers ``SafetyShield`` (single env) and
``ShieldedVectorEnv`` (``gym.make_vec``), and ``ShieldedController`` (any controller or policy).
"""

from physafe.shield.backup import BackupController
from physafe.shield.filter import SafetyFilter, resolve_model
from physafe.shield.wrappers import (
    SafetyShield,
    ShieldedController,
    ShieldedVectorEnv,
)

__all__ = ["SafetyFilter", "BackupController", "SafetyShield", "ShieldedVectorEnv",
           "ShieldedController", "resolve_model"]
