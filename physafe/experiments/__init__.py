"""Deprecated: the old home of configs, training, evaluation, studies and reports.

``physafe.experiments.X`` still imports (with a ``DeprecationWarning``) for one release and
gives the module's new home: :mod:`physafe.config`, :mod:`physafe.training`,
:mod:`physafe.evaluation`, :mod:`physafe.studies`, :mod:`physafe.reporting`, :mod:`physafe.io`.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    "io": "physafe.io", "config": "physafe.config", "train": "physafe.training",
    "evaluation": "physafe.evaluation.rollout", "metrics": "physafe.evaluation.metrics",
    "evaluate_run": "physafe.evaluation.evaluate_run",
    "gym_eval": "physafe.evaluation.gym_eval", "policy": "physafe.evaluation.policy",
    **{m: f"physafe.studies.{m}" for m in ("runner", "jobs", "sweep", "reproduce",
                                           "robustness", "finetune", "shield_study")},
    **{m: f"physafe.reporting.{m}" for m in ("fidelity", "summary", "report", "pareto",
                                             "plotting", "demo")},
}


class _MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``physafe.experiments.X`` to the module that now holds X's code."""

    def find_spec(self, fullname, path=None, target=None):
        prefix, _, leaf = fullname.rpartition(".")
        if prefix == __name__ and leaf in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        new = MOVED[spec.name.rpartition(".")[2]]
        warnings.warn(f"{spec.name} is deprecated and will be removed in the next release; "
                      f"import {new} instead", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module):
        pass  # the new module is already executed


if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _MovedModuleFinder())


def __getattr__(name: str):  # ``physafe.experiments.train`` as an attribute access
    if name in MOVED:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
