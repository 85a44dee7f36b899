"""Real-time plants behind one small interface (:class:`Rig`): Quanser's Aero 2 over its HIL
API, and a simulated rig in its own process reached over a local socket."""

from physafe.rig.base import Rig, RigError, RigSample, parse_spec
from physafe.rig.factory import make_rig

__all__ = ["Rig", "RigError", "RigSample", "make_rig", "parse_spec", "QuanserAero2Rig",
           "SimulatedRig"]


def __getattr__(name):
    # Lazy: the Quanser adapter and the simulated rig import only when asked for.
    if name == "QuanserAero2Rig":
        from physafe.rig.quanser import QuanserAero2Rig

        return QuanserAero2Rig
    if name == "SimulatedRig":
        from physafe.rig.simulated import SimulatedRig

        return SimulatedRig
    raise AttributeError(name)
