"""Physics-informed safety: the H-step lookahead penalty (the paper's L_Safety)."""

from physafe.safety.adaptive import AdaptiveSafetyWeight
from physafe.safety.braking import BrakingLookahead
from physafe.safety.lookahead import SafetyLookahead, clip_straight_through

__all__ = ["AdaptiveSafetyWeight", "SafetyLookahead", "BrakingLookahead", "clip_straight_through"]
