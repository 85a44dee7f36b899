"""Reference controllers on the simulator's own model, evaluated like any policy.

* ``"mpc"``: nonlinear MPC with hard pitch constraints, CasADi + IPOPT
  (:mod:`physafe.controllers.mpc`; needs the optional ``casadi`` dependency);
* ``"lqi"``: LQR with integral action, linearised from the simulator's RK4 step
  (:mod:`physafe.controllers.lqi`); knows nothing about the constraint.

Both follow :class:`physafe.evaluation.rollout.Controller`, so
``evaluate(make_controller("mpc", task), task)`` yields the same metrics as for a policy.
"""

from __future__ import annotations

from physafe.envs.task import Aero2Task, make_task

CONTROLLER_NAMES = ("mpc", "lqi")


def make_controller(name: str, task: Aero2Task | dict | None = None, **options):
    """A controller by name for ``task``; options are the controller's keyword options.

    Unknown names, unknown options and out-of-range values raise ``ValueError`` naming the
    offending option, its value and the allowed range (see :class:`~physafe.controllers.mpc
    .MPCOptions` and :class:`~physafe.controllers.lqi.LQIOptions`).
    """
    if not isinstance(name, str) or name not in CONTROLLER_NAMES:
        raise ValueError(f"unknown controller {name!r}; allowed: {list(CONTROLLER_NAMES)}")
    task = make_task(task)
    if name == "mpc":
        from physafe.controllers.mpc import MPCController

        return MPCController(task, **options)
    from physafe.controllers.lqi import LQIController

    return LQIController(task, **options)


__all__ = ["CONTROLLER_NAMES", "make_controller"]
