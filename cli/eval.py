"""``prowam eval RUN_DIR [DATASET_DIR]``: metrics and plots on held-out episodes, closed-loop rollouts.

A stage-1 run (``--stage progress``, detected from the run): Spearman (VOC) and Kendall
correlation of the predicted semantic completion with time, backward steps, error against
mu_t; metrics.json and PNGs in RUN_DIR/eval_progress (or --out).

A stage-2 run (``--stage wam``): action-chunk L1/MSE (overall and by horizon step) after
Euler flow-matching sampling, gate accuracy/BCE/AUROC against the weak labels on valid
frames, relevance statistics (top-20% mass, split across future frames) by gate label, and
the frozen SS-DTPE's progress metrics; metrics.json and PNGs in RUN_DIR/eval_wam.

``--env NAME`` rolls a stage-2 run out in a gymnasium environment (``prowam/PickPlace-v0``
is the sample task; ``module:id`` imports a module that registers its own) for
``--episodes N`` episodes and reports the success rate and the cumulative stage completion
S_k; ``--video FILE.mp4`` records the first episode.

``--analysis NAME`` runs one of the paper's analyses on a stage-2 run (small backbone):
``failure-stages`` (closed loop, needs --env: failed rollouts by the stage where they failed),
``future-perturbation`` (future latents replaced by noise one horizon group at a time: action
error by horizon and progress stage; with --env also the drop in S_k) or ``attention`` (action ->
future attention with and without HPIM's modulation on a transit and a contact frame, PNGs);
analysis.json and figures in RUN_DIR/analysis/NAME (or --out).

Usage examples:
    prowam eval runs/sample/progress runs/sample/dataset
    prowam eval runs/sample/wam runs/sample/dataset --stage wam
    prowam eval runs/sample/wam --env prowam/PickPlace-v0 --episodes 10 --video runs/sample/rollout.mp4
    prowam eval runs/sample/wam --analysis attention
    prowam eval runs/sample/wam --analysis future-perturbation --env prowam/PickPlace-v0 --episodes 10
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from prowam_cli._common import EXIT_OK, EXIT_USAGE, fail

HELP = "metrics and plots on held-out episodes; closed-loop rollouts in a gymnasium env"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help=HELP, description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("dataset", type=Path, nargs="?", metavar="DATASET_DIR", help="default: the run's dataset")
    p.add_argument("--stage", choices=("progress", "wam"), help="default: the run's stage")
    p.add_argument("--out", type=Path, help="output folder (default RUN_DIR/eval_<stage> or RUN_DIR/eval_closed_loop)")
    p.add_argument("--checkpoint", type=Path, help="a checkpoint folder (default RUN_DIR/checkpoints/last)")
    p.add_argument(
        "--episodes",
        type=str,
        help="offline: comma-separated episode indices (default: the held-out split); with --env: how many rollouts "
        "(default 10)",
    )
    p.add_argument("--stride", type=int, default=1, help="offline wam: evaluate every STRIDE-th frame (default 1)")
    p.add_argument("--seed", type=int, default=0, help="sampling noise seed; with --env the first reset seed")
    p.add_argument("--env", help="closed loop: a gymnasium env id (e.g. prowam/PickPlace-v0)")
    p.add_argument(
        "--env-kwargs",
        help="closed loop: the env's constructor arguments as a JSON object, e.g. '{\"image_size\": 128}'",
    )
    p.add_argument("--video", type=Path, help="closed loop: write the first rollout as an MP4")
    p.add_argument("--n-action-steps", type=int, help="closed loop: actions executed per chunk (default H_a / 2)")
    p.add_argument("--euler-steps", type=int, help="stage 2: Euler steps per chunk (default: the run's)")
    p.add_argument(
        "--async-lead",
        type=int,
        default=0,
        help="closed loop: sample the next chunk in the background, this many ticks before the current one ends "
        "(0: synchronous)",
    )
    p.add_argument(
        "--start-hold",
        action="store_true",
        help="closed loop, with --async-lead L: sample an episode's first chunk in the background too, while the "
        "robot holds still for L ticks (the env's hold_action), so that no tick samples a chunk itself",
    )
    p.add_argument(
        "--async-inpaint",
        action="store_true",
        help="closed loop, with --async-lead L: fix the next chunk's first L actions to those executed meanwhile "
        "and sample the rest to continue them (small backbone)",
    )
    p.add_argument(
        "--gripper-min-hold",
        type=int,
        default=0,
        metavar="N",
        help="closed loop, end-effector chunks in the anchor frame: once the executed gripper command crosses the "
        "phase threshold it keeps that side for at least N ticks (default 0: off)",
    )
    p.add_argument(
        "--relocate-anchors",
        action="store_true",
        help="closed loop, runs with wam.anchors: locate the anchors again in every chunk's frame (default: keep "
        "the episode's first frame's, before the arm covers them)",
    )
    p.add_argument(
        "--analysis",
        choices=("failure-stages", "future-perturbation", "attention"),
        help="stage 2: one of the paper's analyses (see above)",
    )
    p.set_defaults(run=run)


def _stage_of(run_dir: Path) -> str | None:
    """The stage of a prowam run, "wam" for a LeRobot ``prowam`` checkpoint (lerobot-train), else None."""
    from prowam_model.checkpoint import last_checkpoint, lerobot_prowam_folder, read_config

    if lerobot_prowam_folder(run_dir) is not None:
        return "wam"
    ckpt = last_checkpoint(run_dir)
    return None if ckpt is None else read_config(ckpt).get("stage")


def run(args: argparse.Namespace) -> int:
    from prowam_data.dataset import DatasetError
    from prowam_model.checkpoint import CheckpointError
    from prowam_model.episodes import DataError
    from prowam_model.text import TextError

    errors = (CheckpointError, DataError, DatasetError, TextError)
    try:
        stage = args.stage or _stage_of(args.run_dir) or "progress"
        if args.analysis:
            if stage != "wam":
                return fail(f"--analysis needs a stage-2 (wam) run; {args.run_dir} is {stage}")
            return _analysis(args)
        if args.env:
            if stage != "wam":
                print(f"prowam eval --env needs a stage-2 (wam) run; {args.run_dir} is {stage}", file=sys.stderr)
                return EXIT_USAGE
            return _closed_loop(args)
        if stage == "wam":
            return _offline_wam(args)
        return _progress(args)
    except errors as err:
        return fail(str(err))
    except ValueError as err:
        return fail(f"{args.run_dir}: {err}")


def _episodes(args: argparse.Namespace) -> list[int] | None:
    try:
        return [int(e) for e in args.episodes.split(",")] if args.episodes else None
    except ValueError as err:
        raise ValueError(f"--episodes {args.episodes!r} is not a comma-separated list of episode indices") from err


def _progress(args: argparse.Namespace) -> int:
    from prowam_model.progress.eval import evaluate_progress

    metrics = evaluate_progress(args.run_dir, args.dataset, args.out, _episodes(args), args.checkpoint)
    print(f"progress on held-out episodes {metrics['episodes']} ({metrics['checkpoint']})")
    print(
        f"{'episode':>7}  {'frames':>6}  {'spearman':>8}  {'kendall':>7}  {'backward':>8}  {'|s-mu|':>6}"
        f"  {'obs-frozen':>10}  {'act-mean':>8}"
    )
    rows = [*metrics["per_episode"].items(), ("overall", metrics["overall"])]
    for ep, m in rows:
        frames = m.get("frames", "")
        print(
            f"{ep:>7}  {frames:>6}  {m['spearman']:>8.3f}  {m['kendall']:>7.3f}  {m['backward_fraction']:>8.3f}"
            f"  {m['mae_vs_mu']:>6.2f}  {m['sensitivity_observation']:>10.4f}  {m['sensitivity_action']:>8.4f}"
        )
    print("obs-frozen / act-mean: mean |s_t change| / (M - 1) with the inputs frozen at frame 0 / at the mean action")
    out = args.out or args.run_dir / "eval_progress"
    print(f"wrote {out / 'metrics.json'} and plots")
    return EXIT_OK


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


def _offline_wam(args: argparse.Namespace) -> int:
    from prowam_model.wam.eval import evaluate_wam

    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    m = evaluate_wam(args.run_dir, args.dataset, args.out, args.checkpoint, _episodes(args), args.stride, args.seed,
                     euler_steps=args.euler_steps)  # fmt: skip
    a, g = m["action"], m["gate"]
    print(f"{m['variant']} on held-out episodes {m['episodes']} ({m['checkpoint']})")
    print(f"action chunk  L1 {a['l1']:.4f}  MSE {a['mse']:.5f}  (L1 at step 1 {a['l1_by_step'][0]:.4f}, "
          f"at step {len(a['l1_by_step'])} {a['l1_by_step'][-1]:.4f})")  # fmt: skip
    if g.get("available", True):
        print(f"gate d_t      AUROC {_fmt(g['auroc'])}  accuracy {_fmt(g['accuracy'])}  BCE {_fmt(g['bce'])}  "
              f"({g['frames']} valid frames)")  # fmt: skip
    rel = m["relevance"]
    if rel.get("available"):
        for name in ("transit_y1", "interaction_y0"):
            if name in rel:
                r = rel[name]
                share = ", ".join(f"{s:.3f}" for s in r["future_frame_share"])
                print(f"relevance {name:<15} top-20% mass {r['top20_mass']:.3f}  future-frame share [{share}]")
    anchors = m.get("anchors", {})
    for name, r in sorted(anchors.items()):
        if name.startswith("anchor_") and r.get("frames"):
            print(f"{name.replace('_', ' '):<13} median {r['median_px']:.2f} px  90% {r['p90_px']:.2f} px  "
                  f"within 1 px {r['within_1px']:.2f}  ({r['frames']} frames, camera pixels)")  # fmt: skip
    p = m["progress"]
    print(f"progress      mean Spearman {p['mean_spearman']:.3f}  Kendall {p['mean_kendall']:.3f}")
    print(f"wrote {Path(m['out']) / 'metrics.json'} and plots")
    return EXIT_OK


def _closed_loop(args: argparse.Namespace) -> int:
    from prowam_env import EnvError
    from prowam_model.wam.closed_loop import EnvSetupError, evaluate_closed_loop, parse_env_kwargs
    from prowam_model.wam.policy import PolicyError

    try:
        n = int(args.episodes) if args.episodes else 10
    except ValueError:
        return fail(f"--episodes {args.episodes!r}: with --env it is a number of rollouts")
    try:
        m = evaluate_closed_loop(
            args.run_dir, args.env, n, args.seed, args.out, args.video, args.n_action_steps, args.checkpoint,
            progress=sys.stderr.isatty(), euler_steps=args.euler_steps, async_lead=args.async_lead,
            anchor_latch=not args.relocate_anchors, async_inpaint=args.async_inpaint,
            gripper_min_hold=args.gripper_min_hold, start_hold=args.start_hold,
            env_kwargs=parse_env_kwargs(args.env_kwargs),
        )  # fmt: skip
    except (EnvSetupError, EnvError, PolicyError, ValueError) as err:
        return fail(str(err))
    sk = "  ".join(f"{name} {s:.2f}" for name, s in m["stage_completion"].items())
    lo, hi = m["success_ci95"]
    print(
        f"{m['variant']} in {m['env']}: {m['episodes']} episodes, success rate {m['success_rate']:.2f} "
        f"[95% {lo:.2f}, {hi:.2f}]; {sk}"
    )
    if m.get("first_close_error_mm_median") is not None:
        print(f"median TCP-to-cube distance at the first close command: {m['first_close_error_mm_median']:.1f} mm")
    if m.get("video_path"):
        print(f"video of the first rollout: {m['video_path']}")
    print(f"wrote {Path(m['out']) / 'closed_loop.json'}")
    return EXIT_OK


def _analysis(args: argparse.Namespace) -> int:
    from prowam_env import EnvError
    from prowam_model.wam import analysis
    from prowam_model.wam.closed_loop import EnvSetupError

    try:
        n = int(args.episodes) if args.episodes else 10
    except ValueError:
        return fail(f"--episodes {args.episodes!r}: with --analysis it is a number of rollouts")
    try:
        if args.analysis == "failure-stages":
            if not args.env:
                return fail("--analysis failure-stages is a closed-loop analysis: give --env ID")
            m = analysis.failure_stage_analysis(args.run_dir, args.env, n, args.seed, args.out)
            counts = ", ".join(f"{k} {v}" for k, v in m["failure_stages"].items())
            print(f"{m['episodes']} rollouts, success rate {m['success_rate']:.2f}; failed at: {counts}")
        elif args.analysis == "future-perturbation":
            m = analysis.future_perturbation(args.run_dir, args.dataset, args.out, max(args.stride, 1), args.seed,
                                             args.env, n)  # fmt: skip
            for name, r in m["offline"].items():
                stages = "  ".join(f"stage {k} {v:.4f}" for k, v in r["l1_by_stage"].items())
                print(f"futures {name:<5} action L1 {r['l1']:.4f}  ({stages})")
            for name, r in m.get("closed_loop", {}).items():
                sk = "  ".join(f"{k} {v:.2f}" for k, v in r["stage_completion"].items())
                print(f"futures {name:<5} closed loop: success {r['success_rate']:.2f}  {sk}")
        else:
            m = analysis.attention_analysis(args.run_dir, args.dataset, args.out, seed=args.seed)
            for label, r in m["maps"].items():
                print(f"{label}: future attention mass {r['future_mass_with']:.3f} with modulation, "
                      f"{r['future_mass_without']:.3f} without (d_t {r['gate']:.2f}); {r['png']}")  # fmt: skip
    except (analysis.AnalysisError, EnvSetupError, EnvError) as err:
        return fail(str(err))
    print(f"wrote {Path(m['out']) / 'analysis.json'}" + (f" and {m['png']}" if "png" in m else ""))
    return EXIT_OK
