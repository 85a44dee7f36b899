"""Evaluation: metrics defined once (:mod:`.metrics`), rollouts of any controller
(:mod:`.rollout`), policy loading (:mod:`.policy`), and ``physafe evaluate``
(:mod:`.evaluate_run`, :mod:`.gym_eval`)."""
