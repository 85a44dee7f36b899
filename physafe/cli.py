"""physafe command line: train, evaluate, deploy, reproduce, sweep, report, demo. Thin:
parses and delegates."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    from physafe.reporting.demo import run_demo

    print(f"wrote {run_demo(args.out)}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from physafe.config import builtin_config_path, load_config
    from physafe.training import TrainingDiverged, train

    path = args.config
    if path is not None and not path.endswith((".yaml", ".yml")):
        path = builtin_config_path(path)
    overrides = list(args.set or [])
    if args.env is not None:
        overrides.append(f"env={args.env}")
    if args.trainer is not None:
        overrides.append(f"trainer={args.trainer}")
    if args.init_from is not None:
        overrides.append(f"init_from={args.init_from}")
    overrides += _preset_overrides(args)
    cfg = load_config(path, overrides)
    if args.seeds is not None:
        return _train_group(cfg, args)
    try:
        row = train(cfg, args.out, progress=not args.no_progress)
    except TrainingDiverged as err:
        print(f"physafe train: {err}", file=sys.stderr)
        return 3
    print(f"finished {args.out}: update {row.get('update')}, "
          f"return {row.get('episode_return_mean', float('nan')):.2f}")
    return 0


def parse_seed_range(text: str) -> list[int]:
    """``"0-9"`` -> [0, ..., 9]; ``"3,5,8"`` -> [3, 5, 8] (non-negative integers)."""
    try:
        if "-" in text:
            first, last = (int(x) for x in text.split("-", 1))
            seeds = list(range(first, last + 1))
        else:
            seeds = [int(x) for x in text.split(",")]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise SystemExit(f"physafe train: --seeds {text!r}: expected A-B (A <= B) or a comma "
                         "list of integers >= 0, e.g. 0-9")
    return seeds


def _train_group(cfg, args: argparse.Namespace) -> int:
    """``physafe train --seeds A-B``: a seed group into OUT/seed_K (physafe.training.group)."""
    from pathlib import Path

    from physafe.training import TrainingDiverged
    from physafe.training.group import train_group

    seeds = parse_seed_range(args.seeds)
    out = Path(args.out)
    try:
        rows = train_group(cfg, seeds, [out / f"seed_{s}" for s in seeds], out / "group",
                           progress=not args.no_progress)
    except TrainingDiverged as err:
        print(f"physafe train: {err}", file=sys.stderr)
        return 3
    for seed, row in zip(seeds, rows):
        print(f"finished {out / f'seed_{seed}'}: update {row.get('update')}, "
              f"return {row.get('episode_return_mean', float('nan')):.2f}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from physafe.evaluation.evaluate_run import evaluate_target, format_table

    plant = {} if args.mismatch is None else {"mismatch": args.mismatch,
                                               "mismatch_seed": args.mismatch_seed}
    shield = None
    if args.shield:
        shield = {k: v for k, v in (("margin_deg", args.shield_margin),
                                    ("horizon", args.shield_horizon),
                                    ("model", args.shield_model),
                                    ("fit", False if args.shield_no_uncertainty
                                     else args.shield_fit),
                                    ("estimator", args.shield_estimator)) if v is not None}
    result = evaluate_target(args.target, reference=args.reference, episodes=args.episodes,
                             out=args.out, shield=shield, model_params=args.model_params,
                             plant=plant)
    print(f"{args.target} on {result['reference']} ({result['episodes']} episodes)")
    print(format_table(result))
    return 0


def _int_list(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(k) for k in text.split(",") if k.strip())
    except ValueError:
        raise ValueError(f"--delays {text!r}: comma-separated integers, e.g. 0,1,2") from None


def _identify(args: argparse.Namespace) -> int:
    from physafe.identification.run import run_identify

    fit = tuple(n.strip() for n in args.fit.split(",") if n.strip()) if args.fit else None
    result = run_identify(args.out, args.data, plant=args.plant,
                          mismatch_seed=args.mismatch_seed, fit=fit, seconds=args.seconds,
                          window_seconds=args.window_seconds, delays=_int_list(args.delays),
                          thrust=args.thrust, excitation_seed=args.excitation_seed)
    if args.delays:
        print(f"  actuation delay: {result.delay_steps} control step(s)")
    for name in result.fitted:
        print(f"  {name:<22} {result.estimate[name]:.6g} +/- {result.stderr[name]:.2g}")
    for note in result.warnings:
        print(f"  warning: {note}")
    print(f"wrote {args.out}/params.yaml, report.md")
    return 0


def _robustness(args: argparse.Namespace) -> int:
    from physafe.studies.robustness import POLICY_CONFIGS, robustness

    summary = robustness(args.out, runs=args.runs, levels=tuple(args.levels),
                         plants=args.plants, configs=tuple(args.configs or POLICY_CONFIGS),
                         seeds=args.seeds, mpc=not args.no_mpc, workers=args.workers,
                         address=args.address, mpc_plants=args.mpc_plants,
                         identify_seconds=args.identify_seconds,
                         progress=not args.no_progress, shield=args.shield,
                         shield_margin_deg=args.shield_margin,
                         first_plant_seed=args.first_plant_seed)
    print(f"wrote {args.out}/table.md, summary.csv, {', '.join(summary['figures'])} "
          f"({summary['jobs']} plants)")
    return 0


def _preset_overrides(args: argparse.Namespace) -> list[str]:
    """``--preset NAME`` as the override ``preset=NAME`` (after the ``--set`` items)."""
    return [] if getattr(args, "preset", None) is None else [f"preset={args.preset}"]


def _reproduce(args: argparse.Namespace) -> int:
    from physafe.studies.reproduce import PAPER_CONFIGS, reproduce

    if args.out is None:  # another preset's runs must not mix with the paper settings'
        args.out = "results/reproduce" + ("" if args.preset is None else f"_{args.preset}")
    summary = reproduce(args.out, configs=args.configs or PAPER_CONFIGS, seeds=args.seeds,
                        quick=args.quick, overrides=[*(args.set or []),
                                                     *_preset_overrides(args)],
                        workers=args.workers,
                        controllers=tuple(c for c in args.controllers if c != "none"),
                        progress=not args.no_progress, address=args.address,
                        eval_every=args.eval_every, group_size=args.group_size,
                        mix=not args.separate_configs)
    print(f"wrote {args.out}/report.md, summary.csv, table.md, "
          f"{', '.join(summary['figures'])}")
    for claim in summary["claims"]:
        print(f"  [{'holds' if claim['holds'] else 'DOES NOT HOLD'}] {claim['claim']}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from physafe.reporting.pareto import front_members
    from physafe.studies.sweep import sweep

    summary = sweep(args.out, configs=args.config, grid=args.grid or [], seeds=args.seeds,
                    overrides=[*(args.set or []), *_preset_overrides(args)],
                    eval_episodes=args.episodes,
                    eval_every=args.eval_every,
                    controllers=tuple(c for c in args.controllers if c != "none"),
                    address=args.address, workers=args.workers,
                    progress=not args.no_progress, group_size=args.group_size,
                    mix=not args.separate_configs)
    print(f"wrote {args.out}/report.md, summary.csv, table.md, "
          f"{', '.join(summary['figures'])}")
    print(f"  Pareto front (safe RMSE vs violation rate): "
          f"{', '.join(front_members(summary['rows'])) or 'none'}")
    return 0


def _report(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from physafe.reporting.report import write_outputs

    meta_path = Path(args.out) / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    summary = write_outputs(Path(args.out), meta, sb3_dir=args.sb3, also=args.also or ())
    print(f"wrote {args.out}/report.md, summary.csv, table.md, "
          f"{', '.join(summary['figures'])}")
    return 0


def _finetune(args: argparse.Namespace) -> int:
    from pathlib import Path

    from physafe.studies.finetune import finetune_study
    from physafe.studies.robustness import find_policies

    runs = list(args.init_from or [])
    if args.runs:
        found = find_policies(Path(args.runs) / "runs", [args.config], args.seeds)
        if not found:
            raise FileNotFoundError(f"{args.runs}/runs/{args.config}/seed_<k>/policy.pt: no "
                                    "finished run")
        runs += [f["run_dir"] for f in found]
    if not runs:
        raise ValueError("finetune: give --runs REPRODUCTION_DIR or --init-from RUN_DIR ...")
    summary = finetune_study(args.out, runs, level=args.level, plant_seed=args.plant_seed,
                             steps=args.steps, learning_rate=args.learning_rate,
                             overrides=tuple(args.set or ()), workers=args.workers,
                             address=args.address, identify_seconds=args.identify_seconds,
                             progress=not args.no_progress)
    print(f"wrote {args.out}/table.md, summary.json ({len(runs)} runs x before/identified/"
          f"nominal; {sum(r['n'] for r in summary['rows'])} rows)")
    return 0


def _deploy(args: argparse.Namespace) -> int:
    from physafe.rig.deploy import deploy

    result = deploy(args.target, args.rig, args.out, reference=args.reference,
                    seconds=args.seconds, shield=args.shield, shield_model=args.shield_model,
                    shield_margin_deg=args.shield_margin, model_params=args.model_params,
                    theta_max_deg=args.theta_max, rescale_actions=args.rescale_actions,
                    estimator=args.estimator, hard_margin_deg=args.hard_margin,
                    max_missed=args.max_missed, progress=not args.no_progress,
                    rig_options=_rig_options(args), shield_estimator=args.shield_estimator)
    loop, stop = result["loop"], result["stop"]
    print(f"{args.target} on {args.rig}: {result['steps']} steps, stop: {stop['reason']}"
          + (f" ({stop['detail']})" if stop["detail"] else ""))
    for key in ("rmse_deg", "rmse_safe_deg", "violation_rate", "max_exceedance_deg",
                "shield_intervention_rate"):
        if key in result:
            print(f"  {key:<26} {result[key]:.4g}")
    print(f"  compute p99 {loop['compute_ms_p99']:.3f} ms, period jitter p99 "
          f"{loop['period_jitter_ms_p99']:.3f} ms, deadline misses {loop['deadline_misses']}")
    print(f"wrote {args.out}/log.csv, eval.json")
    return 0 if stop["reason"] == "completed" else 3


def _rig_options(args: argparse.Namespace) -> dict:
    if args.rig_max_voltage is None:
        return {}
    if not args.rig.startswith(("sim", "lockstep")):
        raise ValueError(f"--rig-max-voltage {args.rig_max_voltage}: only for simulated rigs "
                         f"(sim:...); a Quanser rig's limit is its driver's")
    return {"max_voltage": args.rig_max_voltage}


def _rig_finetune(args: argparse.Namespace) -> int:
    from physafe.rig.online import rig_finetune

    summary = rig_finetune(args.target, args.rig, args.out, minutes=args.minutes,
                           episode_seconds=args.episode_seconds,
                           reidentify_every=args.reidentify_every,
                           identify_seconds=args.identify_seconds,
                           learning_rate=args.learning_rate,
                           rescale_actions=args.rescale_actions, seed=args.seed,
                           progress=not args.no_progress, rig_options=_rig_options(args),
                           model_params=args.model_params,
                           shield_estimator=args.shield_estimator)
    print(f"{args.target} on {args.rig}: {summary['episodes']} episodes, "
          f"{summary['rig_seconds'] / 60:.1f} rig minutes, {summary['model_updates']} model "
          f"updates, {summary['violating_samples']} violating samples, stop: "
          f"{summary['stop']}")
    print(f"wrote {args.out}/log.csv, progress.csv, models.csv, checkpoint.pt, policy.pt")
    return 0 if summary["stop"] == "completed" else 3


def _add_deploy_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", required=True, metavar="SPEC",
                   help="sim:LEVEL:SEED[:SPEEDUP] (a simulated rig in its own process; LEVEL "
                        "none|mild|moderate|severe), sim:PARAMS.yaml[:SPEEDUP], or "
                        "quanser[:BOARD] (Quanser's HIL API; BOARD default 0, or a tcpip:// "
                        "identifier of Quanser Interactive Labs), or lockstep:LEVEL:SEED (the "
                        "simulator's plant in this process, no clock: control studies)")
    p.add_argument("--out", required=True, help="directory for log.csv, eval.json")
    p.add_argument("--theta-max", type=float, metavar="DEG",
                   help="the limit on this rig (default: the target's own; a policy trained "
                        "for another one is refused)")
    p.add_argument("--rescale-actions", action="store_true",
                   help="map a = +/-1 to the rig's largest voltage when the target's action "
                        "range exceeds it (default: refuse)")
    p.add_argument("--rig-max-voltage", type=float, metavar="V",
                   help="a simulated rig's largest voltage (default 15, as Quanser's driver; "
                        "24 = the model's range)")
    p.add_argument("--estimator", default="ekf", choices=("ekf", "diff"),
                   help="pitch rate: the model's EKF fed by encoder differences (default), or "
                        "the differences alone")
    p.add_argument("--hard-margin", type=float, default=10.0, metavar="DEG",
                   help="safe stop when |theta| > theta_max + this (default 10 deg)")
    p.add_argument("--max-missed", type=int, default=2, metavar="N",
                   help="safe stop after N consecutive missed deadlines (default 2)")
    p.add_argument("--shield-model", metavar="YAML", help="the shield's model (params.yaml)")
    p.add_argument("--shield-margin", type=float, metavar="DEG",
                   help="shield margin below the limit, deg (default 0.5 on a rig: the "
                        "encoder count plus pitch noise)")
    p.add_argument("--no-progress", action="store_true", help="no live status line")


def _add_runner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--address", help="join a running Ray cluster: auto or HOST:PORT "
                                     "(default: start a local Ray on this machine)")
    p.add_argument("--workers", type=int, help="CPUs of the local Ray (default: all; 1: run "
                                               "in this process, without Ray)")
    p.add_argument("--group-size", type=int, default=30, metavar="N",
                   help="train up to N runs in one process, their minibatch steps stacked "
                        "(physafe.training.group; default 30; cut to share the workers; "
                        "1: each run alone, the numbers of `physafe train`)")
    p.add_argument("--separate-configs", action="store_true",
                   help="one configuration per seed group (default: configurations that "
                        "differ only in lambda, as the paper's three, share their groups)")
    p.add_argument("--eval-every", type=int, metavar="UPDATES",
                   help="evaluate the profile every this many updates during training "
                        "(safety over training, time to a safe policy)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="physafe", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="simulate the open-loop plant and plot its response")
    demo.add_argument("--out", default="results/demo")
    demo.set_defaults(func=_demo)

    tr = sub.add_parser("train", help="train one run (resumes if DIR holds a checkpoint)")
    tr.add_argument("--config", help="YAML file, or a built-in name: naive, balanced, "
                                     "overpenalised, balanced_h6, balanced_h10, fast, "
                                     "ppo_lagrangian, reward_shaping, balanced_braking")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config key (repeatable), e.g. --set safety.lam=150")
    tr.add_argument("--env", help="train on a Gymnasium id instead of the Aero 2")
    tr.add_argument("--trainer", choices=("physafe", "sb3"),
                    help="physafe's PPO (default) or Stable-Baselines3's (config key trainer)")
    tr.add_argument("--init-from", metavar="RUN_DIR",
                    help="start from the final policy of a finished run (fine-tuning)")
    tr.add_argument("--preset", metavar="NAME", help="named PPO settings laid under "
                     "each config (sb3: SB3's PPO defaults, the paper configs' own; "
                     "large_batch: physafe's earlier 64 x 64-step settings)")
    tr.add_argument("--out", required=True, help="run directory (with --seeds: the "
                                                 "directory of OUT/seed_K)")
    tr.add_argument("--seeds", metavar="A-B", help="train these seeds as one seed group in "
                    "this process (0-9 or 1,4,7): run directories OUT/seed_K, the group's "
                    "checkpoint in OUT/group (physafe.training.group)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("evaluate", help="evaluate a run directory or a controller (mpc, lqi)")
    ev.add_argument("target", help="run directory, or a controller name")
    ev.add_argument("--episodes", type=int, default=10, help="random-step episodes")
    ev.add_argument("--reference", default="profile", choices=("steps", "scurve", "profile"))
    ev.add_argument("--out", help="directory for eval.json (default: the run directory)")
    ev.add_argument("--model-params", metavar="PARAMS.yaml",
                    help="the controller's model (e.g. DIR/params.yaml of physafe identify)")
    ev.add_argument("--mismatch", choices=("none", "mild", "moderate", "severe"),
                    help="evaluate on a mismatched plant of this level")
    ev.add_argument("--mismatch-seed", type=int, default=0, help="which plant (--mismatch)")
    ev.add_argument("--shield", action="store_true",
                    help="act through the runtime safety shield (writes eval_shield.json)")
    ev.add_argument("--shield-margin", type=float, metavar="DEG",
                    help="shield margin below the limit, deg (default 0.1)")
    ev.add_argument("--shield-horizon", type=int, metavar="STEPS",
                    help="backup steps the shield simulates (default 30)")
    ev.add_argument("--shield-model", metavar="YAML",
                    help="the shield's model: a YAML file of Aero2Params fields (default "
                         "nominal), e.g. physafe identify's params.yaml (its delay_steps "
                         "too); with a fit.json beside it the shield certifies the "
                         "identified uncertainty (3 standard errors, 3 noise std)")
    ev.add_argument("--shield-fit", metavar="FIT_JSON",
                    help="the identification's fit.json (standard errors, noise) for "
                         "--shield-model (default: the one beside it)")
    ev.add_argument("--shield-no-uncertainty", action="store_true",
                    help="certify the --shield-model point model only (no fit.json)")
    ev.add_argument("--shield-estimator", choices=("ekf",),
                    help="certify from an extended Kalman filter's estimate on the shield's "
                         "identified model, over the filter's error box instead of the "
                         "sensors' (needs --shield-model with its fit.json)")
    ev.set_defaults(func=_evaluate)

    ide = sub.add_parser("identify", help="fit the model's parameters to recorded data "
                                          "(CSV) or to an experiment on a simulated plant")
    ide.add_argument("--data", nargs="+", metavar="FILE.csv", help="recorded experiments")
    ide.add_argument("--plant", choices=("none", "mild", "moderate", "severe"),
                     help="run a safe excitation on a simulated plant of this mismatch")
    ide.add_argument("--mismatch-seed", type=int, default=0, help="which plant (with --plant)")
    ide.add_argument("--seconds", type=float, default=60.0, help="experiment length (--plant)")
    ide.add_argument("--excitation-seed", type=int, default=None,
                     help="seed of the experiment's excitation and sensor noise (--plant; "
                          "default: --mismatch-seed)")
    ide.add_argument("--fit", help="comma-separated Aero2Params names (default: Kpp,Dp,Ksp,"
                                   "K,tau,K1_scale,tau1_scale; --plant adds v_deadzone,Dc,"
                                   "reverse_thrust_ratio)")
    ide.add_argument("--window-seconds", type=float, default=3.0,
                     help="multiple-shooting window length")
    ide.add_argument("--delays", metavar="K,K,...",
                     help="candidate actuation delays in control steps, e.g. 0,1,2: fit each, "
                          "keep the best on the held-out data (default: no delay)")
    ide.add_argument("--thrust", choices=("linear", "quadratic", "auto"),
                     help="thrust law: F = Kpp w, F = kf w|w|, or auto (fit both, keep the "
                          "smaller pitch residual); default auto with --plant, linear with "
                          "--data")
    ide.add_argument("--out", required=True, help="directory for params.yaml, report.md")
    ide.set_defaults(func=_identify)

    rob = sub.add_parser("robustness", help="policies and MPC (nominal / identified model) "
                                            "on mismatched plants")
    rob.add_argument("--out", default="results/robustness")
    rob.add_argument("--runs", help="a reproduction directory (with runs/<config>/seed_<k>)")
    rob.add_argument("--levels", nargs="+", default=["none", "mild", "moderate", "severe"])
    rob.add_argument("--plants", type=int, default=5, help="plants drawn per level")
    rob.add_argument("--configs", nargs="+", help="configurations of --runs (default: naive "
                                                  "balanced overpenalised balanced_h6)")
    rob.add_argument("--seeds", type=int, default=3, help="seeds per configuration")
    rob.add_argument("--no-mpc", action="store_true", help="skip the MPC rows")
    rob.add_argument("--mpc-plants", type=int, default=None, metavar="N",
                     help="identification and MPC on the first N plants per level only "
                          "(default: all)")
    rob.add_argument("--identify-seconds", type=float, default=60.0,
                     help="length of each plant's identification experiment, s (default 60; "
                          "240 s determines the friction pair that 60 s leaves poorly "
                          "determined)")
    rob.add_argument("--workers", type=int, default=None,
                     help="local Ray CPUs (default: all; 1 runs in this process without Ray)")
    rob.add_argument("--address", help="join a running Ray cluster: auto or HOST:PORT")
    rob.add_argument("--shield", action="store_true",
                     help="also each policy behind the runtime shield: the nominal model + "
                          "--shield-margin, and the model identified on the plant with its "
                          "uncertainty, and on noisy plants the same from an EKF's estimate "
                          "(rows '<config> + shield (nominal|identified|identified, EKF)')")
    rob.add_argument("--shield-margin", type=float, default=0.1,
                     help="the nominal shield's hand margin, deg (default 0.1)")
    rob.add_argument("--first-plant-seed", type=int, default=0,
                     help="mismatch seed of each level's first plant (default 0; seeds no "
                          "test uses, e.g. 100, for held-out plants)")
    rob.add_argument("--no-progress", action="store_true")
    rob.set_defaults(func=_robustness)

    ft = sub.add_parser("finetune", help="fine-tune trained policies on a mismatched plant "
                                         "with the identified vs the nominal lookahead model")
    ft.add_argument("--out", required=True, help="output directory (resumes)")
    ft.add_argument("--runs", help="a reproduction directory (runs/<config>/seed_<k>)")
    ft.add_argument("--config", default="balanced", help="configuration of --runs "
                                                         "(default balanced)")
    ft.add_argument("--seeds", type=int, default=None,
                    help="first N finished seeds of --config (default: all)")
    ft.add_argument("--init-from", nargs="+", metavar="RUN_DIR", help="explicit runs")
    ft.add_argument("--level", default="moderate", choices=("mild", "moderate", "severe"),
                    help="mismatch level of the plant (default moderate)")
    ft.add_argument("--plant-seed", type=int, default=0, help="which plant of the level")
    ft.add_argument("--steps", type=int, default=300_000, help="steps per fine-tuning run")
    ft.add_argument("--learning-rate", type=float, default=1e-4,
                    help="initial learning rate (annealed to 0; default 1e-4)")
    ft.add_argument("--identify-seconds", type=float, default=60.0,
                    help="length of the identification experiment, s (default 60)")
    ft.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config key in every fine-tuning run (repeatable)")
    ft.add_argument("--address", help="join a running Ray cluster: auto or HOST:PORT")
    ft.add_argument("--workers", type=int, help="local Ray CPUs (default: all; 1: in this "
                                                "process, without Ray)")
    ft.add_argument("--no-progress", action="store_true")
    ft.set_defaults(func=_finetune)

    dp = sub.add_parser("deploy", help="run a run directory, mpc or lqi on a rig in real time "
                                       "(log.csv for identify, eval.json)")
    dp.add_argument("target", help="run directory (either trainer), mpc or lqi")
    dp.add_argument("--reference", default="profile",
                    help="profile (default), steps, or FILE.csv with a target_deg column "
                         "(one row per 0.1 s)")
    dp.add_argument("--seconds", type=float,
                    help="run length (default: profile 76 s, steps 30 s, the file's length)")
    dp.add_argument("--shield", action="store_true", help="act through the runtime shield")
    dp.add_argument("--model-params", metavar="PARAMS.yaml",
                    help="the controller's model (mpc, lqi), as in physafe evaluate")
    dp.add_argument("--shield-estimator", choices=("ekf",),
                    help="the shield certifies from the loop's EKF on its identified model, "
                         "over the filter's error box (needs --shield-model with its "
                         "fit.json); the preflight waits at zero volts for the filter to "
                         "settle and stops a rig noisier than the fit")
    _add_deploy_options(dp)
    dp.set_defaults(func=_deploy)

    rf = sub.add_parser("rig-finetune", help="PPO on a rig in real time, shield on, the model "
                                             "re-identified from the run's log (resumes)")
    rf.add_argument("target", help="run directory of physafe's trainer")
    rf.add_argument("--rig", required=True, metavar="SPEC", help="as for deploy")
    rf.add_argument("--minutes", type=float, required=True, help="rig time to spend")
    rf.add_argument("--out", required=True, help="output directory (resumes)")
    rf.add_argument("--episode-seconds", type=float, default=20.0)
    rf.add_argument("--reidentify-every", type=int, default=2, metavar="K",
                    help="re-identify the model every K episodes (default 2)")
    rf.add_argument("--identify-seconds", type=float, default=120.0,
                    help="the last this-many seconds of the log each fit uses")
    rf.add_argument("--learning-rate", type=float, default=1e-4)
    rf.add_argument("--model-params", metavar="PARAMS.yaml",
                    help="starting model of the shield and the lookahead (default: the run's)")
    rf.add_argument("--shield-estimator", choices=("ekf",),
                    help="the shield certifies from the loop's EKF on each identified model "
                         "(needs --model-params with its fit.json)")
    rf.add_argument("--rescale-actions", action="store_true")
    rf.add_argument("--rig-max-voltage", type=float, metavar="V",
                    help="a simulated rig's largest voltage (default 15, as Quanser's driver)")
    rf.add_argument("--seed", type=int, default=0)
    rf.add_argument("--no-progress", action="store_true")
    rf.set_defaults(func=_rig_finetune)

    rep = sub.add_parser("reproduce", help="the paper's experiment: configs x seeds, figures, "
                                           "table, report (resumes where it stopped)")
    rep.add_argument("--out", default=None, help="output directory (default: "
                     "results/reproduce, or results/reproduce_PRESET with --preset)")
    rep.add_argument("--seeds", type=int, help="seeds per configuration (default 10; quick 2)")
    rep.add_argument("--configs", nargs="+", default=None,
                     help="built-in names or YAML files (default: naive balanced "
                          "overpenalised)")
    rep.add_argument("--quick", action="store_true", help="a minutes-long first look")
    rep.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a config key in every run (repeatable)")
    rep.add_argument("--controllers", nargs="*", default=["mpc", "lqi"],
                     help="reference controllers evaluated beside the policies (default: mpc "
                          "lqi; `--controllers none` or an empty list skips them)")
    rep.add_argument("--preset", metavar="NAME", help="named PPO settings laid under "
                     "each config (sb3: SB3's PPO defaults, the paper configs' own; "
                     "large_batch: physafe's earlier 64 x 64-step settings)")
    rep.add_argument("--no-progress", action="store_true")
    _add_runner_options(rep)
    rep.set_defaults(func=_reproduce)

    sw = sub.add_parser("sweep", help="configs x a grid of config values x seeds on Ray; "
                                      "summary, Pareto figure, report (resumes)")
    sw.add_argument("--config", action="append", required=True,
                    help="built-in name or YAML file (repeatable: several configs at once)")
    sw.add_argument("--grid", action="append", metavar="KEY=V1,V2,...",
                    help="values of one config key (repeatable; the grid is their product), "
                         "e.g. --grid safety.lam=0,10,150 --grid safety.horizon=3,6")
    sw.add_argument("--seeds", type=int, default=1, help="seeds per setting (default 1)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config key in every run (repeatable)")
    sw.add_argument("--episodes", type=int, default=10,
                    help="random-step evaluation episodes per run (default 10)")
    sw.add_argument("--controllers", nargs="*", default=["mpc", "lqi"],
                    help="reference controllers (default: mpc lqi; `none` skips them)")
    sw.add_argument("--preset", metavar="NAME", help="named PPO settings laid under "
                     "each config (sb3: SB3's PPO defaults, the paper configs' own; "
                     "large_batch: physafe's earlier 64 x 64-step settings)")
    sw.add_argument("--out", required=True, help="output directory")
    sw.add_argument("--no-progress", action="store_true")
    _add_runner_options(sw)
    sw.set_defaults(func=_sweep)

    rp = sub.add_parser("report", help="redraw the summary, figures and report of an output "
                                       "directory from its finished runs (trains nothing)")
    rp.add_argument("--out", required=True, help="output directory of reproduce or sweep")
    rp.add_argument("--sb3", metavar="DIR", help="a reproduction trained with trainer=sb3: add "
                    "its fidelity section (final metrics, curves, early destabilisation)")
    rp.add_argument("--also", action="append", metavar="DIR", help="a reproduction under "
                    "other PPO settings (e.g. `reproduce --preset large_batch`): its tables "
                    "and claims, labelled with its settings (repeatable)")
    rp.set_defaults(func=_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"physafe {args.command}: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # a rig that fails to open (RigError), named by the rig
        from physafe.rig.base import RigError

        if not isinstance(err, RigError):
            raise
        print(f"physafe {args.command}: rig error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
