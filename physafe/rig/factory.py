"""Rigs by spec string (``sim:LEVEL:SEED[:SPEEDUP]``, ``quanser[:BOARD]``; see
:func:`physafe.rig.base.parse_spec`). Kept apart from :mod:`.base` so the interface imports
none of its implementations; each is imported only when its spec is asked for."""

from __future__ import annotations

from physafe.rig.base import Rig, parse_spec


def make_rig(spec: str, **kwargs) -> Rig:
    """The rig a spec names (not yet opened); ``kwargs`` go to its constructor."""
    kind, args = parse_spec(spec)
    if kind == "quanser":
        from physafe.rig.quanser import QuanserAero2Rig

        return QuanserAero2Rig(board=args["board"], **kwargs)
    from physafe.rig.simulated import SimulatedRig

    return SimulatedRig(**args, **kwargs)


__all__ = ["make_rig"]
