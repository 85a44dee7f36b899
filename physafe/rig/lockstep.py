"""A rig in lock step with the loop: the simulator's plant stepped in this process, no clock.

``LockstepRig("moderate", 901)`` is the plant of ``physafe evaluate --mismatch moderate
--mismatch-seed 901`` (:class:`~physafe.envs.BatchedAero2Env`, float64: the preset's
parameters, effects, sensor noise and actuation delay) behind the :class:`Rig` interface,
with the pitch encoder's 0.125 deg quantisation. ``read`` returns at once: the plant
advances one period per command. For studies of *control* on a rig (deployment, rig
fine-tuning) whose numbers must not depend on how loaded the machine is; timing and
process-level faults are :class:`~physafe.rig.simulated.SimulatedRig`'s job (real clock,
own process, watchdog). Spec: ``lockstep:LEVEL:SEED`` (:func:`make_lockstep`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from physafe.rig.base import Rig, RigError, RigSample

ENCODER_QUANTUM = 2 * math.pi / 2880
HOURS = 10.0  # episode length of the underlying env (never reached by a study)


class LockstepRig(Rig):
    """The plant of mismatch ``level`` / ``seed`` as a rig (module docstring)."""

    lockstep = True  # no clock (rig fine-tuning paces its holds at real time)

    def __init__(self, level: str = "none", seed: int = 0, max_voltage: float = 24.0,
                 quantise: bool = True):
        from physafe.envs import BatchedAero2Env, make_task

        self.task = make_task(mismatch=level, mismatch_seed=seed, reference="profile",
                              episode_seconds=HOURS * 3600)
        self.env = BatchedAero2Env(1, self.task, dtype=torch.float64)
        self.period = self.task.dt
        self.max_voltage = float(max_voltage)
        self.quantise = quantise
        self.v_max = self.task.plant.params.v_max
        self.k = -1
        self._cmd = np.zeros(2)
        self.stopped = True
        self.true_theta: list[float] = []  # the plant's pitch at each sample, rad (studies)

    def open(self) -> None:
        self.env.reset(seed=0)
        self.true_theta = []
        self.k = -1
        self._cmd = np.zeros(2)
        self.stopped = False

    def read(self) -> RigSample:
        if self.k >= 0:  # the command held over the last period
            a = torch.as_tensor(self._cmd[None] / self.v_max, dtype=torch.float64)
            self.env.step(a)
        self.k += 1
        self.true_theta.append(float(self.env.physical_state[0, 0]))
        m = self.env.measured_state[0].numpy() if self.env.plant.noisy \
            else self.env.physical_state[0].numpy()
        theta = float(m[0])
        if self.quantise:
            theta = round(theta / ENCODER_QUANTUM) * ENCODER_QUANTUM
        return RigSample(self.k * self.period, theta, float(m[2]), float(m[3]))

    def _write(self, voltages: np.ndarray) -> None:
        if self.stopped:
            raise RigError("lockstep rig is stopped (safe_stop): open() again")
        self._cmd = np.asarray(voltages, dtype=np.float64).copy()

    def safe_stop(self) -> None:
        self._cmd = np.zeros(2)
        self.stopped = True

    def close(self) -> None:
        self.safe_stop()

    @property
    def true_state(self) -> np.ndarray:
        """The plant's physical state now, (4,) SI (for studies)."""
        return self.env.physical_state[0].numpy().copy()


def make_lockstep(spec: str, **kwargs) -> LockstepRig:
    """``lockstep:LEVEL:SEED`` -> :class:`LockstepRig`; ValueError naming the spec."""
    parts = spec.split(":")
    if len(parts) != 3 or parts[0] != "lockstep":
        raise ValueError(f"rig spec {spec!r}: expected lockstep:LEVEL:SEED")
    try:
        seed = int(parts[2])
    except ValueError:
        raise ValueError(f"rig spec {spec!r}: SEED {parts[2]!r} is not an integer") from None
    return LockstepRig(parts[1], seed, **kwargs)


__all__ = ["LockstepRig", "make_lockstep"]
