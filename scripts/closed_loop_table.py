"""ProWAM variants and stock LeRobot policies trained on one dataset and split, evaluated closed loop side by side.

Every row trains on the training episodes of the stage-1 run ``--progress`` (its ``split.json``;
the held-out episodes stay unseen by every row) for the same number of training samples (steps x
batch), then rolls out in ``prowam/PickPlace-v0`` (or each ``--env``: the tasks of a multi-task
dataset, e.g. ``prowam_env.metaworld:prowam/Metaworld-pick-place-v3``) on the same seeded scenes (``--seed``,
``--seed + 1``, ...; the generator's episodes are drawn with their own seed, so none of these
scenes is a training scene), through the same evaluator (``prowam_env.rollout``; LeRobot
checkpoints run their saved pre/post-processors as ``lerobot-eval`` does). Rows:

- ``prowam``, ``no_hpim``, ``action_only``, ``joint``: ``prowam train --stage wam`` with ``--wam-config``
  and the variant switched;
- the ablation rows of the paper's tables (``ABLATION_ROWS``; ``--rows ablations`` takes them all):
  the ``prowam`` row with one switch changed; the SS-DTPE rows (objectives, aggregator) first train
  their own stage-1 run in ``OUT/<row>/progress`` from ``--progress``'s config with the switch
  changed and its held-out episodes;
- ``act``, ``diffusion``: ``lerobot-train --policy.type=act|diffusion`` with
  ``pretrained_backbone_weights=null`` (nothing is downloaded) and the size flags of ``LEROBOT_ROWS``
  (reduced only through the policies' own flags, for the CPU; printed in the table).

Each row keeps its results in ``OUT/<row>/``: the run, ``train_time.json`` (wall time of every
training segment, a killed one's up to its last write), ``closed_loop.json``, ``loss.csv`` and,
for the ProWAM rows, ``offline.json`` (``prowam eval``'s metrics on the held-out episodes:
action-chunk L1 by horizon, gate AUROC). A rerun skips finished rows, resumes a row's training
from its last checkpoint and evaluates rows whose training finished, so the table survives
interruptions (``--report`` prints the finished rows' table and names the others, running
nothing). A finished row needs only its record (``RECORD_FILES``: a few kB, no checkpoint):
``--records DIR`` copies every finished row's record to ``DIR/<row>/``, and a table whose OUT holds
such records goes on with the rows they lack. Prints one table (also
``OUT/table.md`` and ``OUT/table.json``) and draws the loss curves (``OUT/loss_curves.png``)::

    .venv/bin/python scripts/closed_loop_table.py runs/dev/dataset --progress runs/dev/progress \\
        --out runs/dev/table --episodes 50
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class WAMRow:
    """A ProWAM row: its variant and the switches it changes in the WAM, HPIM and stage-1 configs."""

    variant: str = "prowam"
    model: dict[str, Any] = dataclasses.field(default_factory=dict)  # WAMConfig fields
    hpim: dict[str, Any] = dataclasses.field(default_factory=dict)  # HPIMConfig fields
    progress: dict[str, Any] = dataclasses.field(default_factory=dict)  # SSDTPEConfig fields: its own stage 1
    paper: str = ""  # the paper's table and row

    def flags(self) -> str:
        parts = [f"variant={self.variant}"] if self.variant != "prowam" else []
        for prefix, table in (("", self.model), ("hpim.", self.hpim), ("ss_dtpe.", self.progress)):
            parts += [
                f"{prefix}{k}={json.dumps(v) if isinstance(v, str) else str(v).lower()}" for k, v in table.items()
            ]
        return " ".join(parts)


WAM_ROWS: dict[str, WAMRow] = {
    "prowam": WAMRow(paper="the full model"),
    "no_hpim": WAMRow("no_hpim", paper="tab:component_ablation, SS-DTPE only"),
    "action_only": WAMRow("action_only", paper="the action-only WAM of the diagnostics"),
    "joint": WAMRow("joint", paper="tab:component_ablation, neither SS-DTPE nor HPIM"),
}
# One switch each; the rest is the prowam row (the paper's table and row name in `paper`).
ABLATION_ROWS: dict[str, WAMRow] = {
    "hpim_only": WAMRow(model={"progress_source": "stateless"}, paper="tab:component_ablation, HPIM only"),
    "time_only": WAMRow(model={"progress_source": "time_only"}, paper="tab:progress_source_analysis, Time-Only"),
    "no_inter": WAMRow(hpim={"gate": "one"}, paper="tab:hpim_ablation, w/o Inter. (d_t = 1)"),
    "no_intra": WAMRow(hpim={"relevance": "uniform"}, paper="tab:hpim_ablation, w/o Intra. (omega = 1)"),
    "uniform_schedule": WAMRow(hpim={"schedule": "uniform"}, paper="tab:hpim_ablation, uniform schedule"),
    "no_progress_dynamics": WAMRow(
        hpim={"use_delta_z": False}, paper="tab:hpim_progress_condition_ablation, w/o Progress Dynamics"
    ),
    "gate_no_progress": WAMRow(
        hpim={"gate_progress": False}, paper="tab:hpim_progress_condition_ablation, Global Gate w/o Progress"
    ),
    "relevance_no_progress": WAMRow(
        hpim={"relevance_progress": False}, paper="tab:hpim_progress_condition_ablation, Local Relevance w/o Progress"
    ),
    "path_all_future": WAMRow(hpim={"path": "all_future"}, paper="tab:modulation_path_ablation, All-to-Future"),
    "path_action_visual": WAMRow(
        hpim={"path": "action_visual"}, paper="tab:modulation_path_ablation, Action-to-Visual"
    ),
    "no_gate_supervision": WAMRow(
        hpim={"gate_supervision": False}, paper="tab:gate_supervision_analysis, w/o Gate Supervision"
    ),
    "objectives_off": WAMRow(
        progress={"use_sem": False, "use_ord": False, "use_temp": False},
        paper="tab:ss_dtpe_objective_ablation, no objective (a seeded random encoder)",
    ),
    "temp_only": WAMRow(progress={"use_sem": False, "use_ord": False}, paper="tab:ss_dtpe_objective_ablation, Temp."),
    "sem_only": WAMRow(progress={"use_ord": False, "use_temp": False}, paper="tab:ss_dtpe_objective_ablation, i)"),
    "sem_ord": WAMRow(progress={"use_temp": False}, paper="tab:ss_dtpe_objective_ablation, i) + ii)"),
    "aggregator_none": WAMRow(progress={"aggregator": "none"}, paper="tab:ss_dtpe_ablation, w/o Aggregator"),
    "aggregator_lstm": WAMRow(progress={"aggregator": "lstm"}, paper="tab:ss_dtpe_ablation, LSTM"),
    "aggregator_transformer": WAMRow(progress={"aggregator": "transformer"}, paper="tab:ss_dtpe_ablation, Transformer"),
    # not in the paper: the earlier routing here, progress tokens in the context as well as through HPIM
    "hpim_context": WAMRow(model={"progress_routing": "hpim+context"}, paper="(not in the paper)"),
}
ALL_WAM_ROWS = {**WAM_ROWS, **ABLATION_ROWS}
# Stock LeRobot policies: their own flags only; sizes reduced for a 2-core CPU where named here.
LEROBOT_ROWS: dict[str, list[str]] = {
    "act": [
        "--policy.type=act",
        "--policy.dim_model=256",
        "--policy.dim_feedforward=1024",
        "--policy.chunk_size=16",
        "--policy.n_action_steps=8",
    ],
    # ACT with its optimizer flags at the ProWAM rows' peak lr (its default 1e-5 leaves its loss falling at
    # 3000 x 32 here): what ACT reaches at this budget when its own lr does not hold it back
    "act_lr1e-4": [
        "--policy.type=act",
        "--policy.dim_model=256",
        "--policy.dim_feedforward=1024",
        "--policy.chunk_size=16",
        "--policy.n_action_steps=8",
        "--policy.optimizer_lr=1e-4",
        "--policy.optimizer_lr_backbone=1e-4",
    ],
    "diffusion": [
        "--policy.type=diffusion",
        "--policy.down_dims=[128,256,512]",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
    ],
}
COMMON_LEROBOT = [
    "--policy.pretrained_backbone_weights=null",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
    "--wandb.enable=false",
    "--env_eval_freq=0",
]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, help="a labeled dataset (label-gates, label-prefix)")
    p.add_argument("--progress", type=Path, required=True, help="the stage-1 run: frozen SS-DTPE and the split")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument(
        "--rows",
        default="prowam,no_hpim,action_only,act,diffusion",
        help=f"comma-separated, from {[*ALL_WAM_ROWS, *LEROBOT_ROWS]}; 'ablations' = every ablation row",
    )
    p.add_argument("--offline-stride", type=int, default=8, help="ProWAM rows: frame stride of the offline metrics")
    p.add_argument("--wam-config", type=Path, default=REPO / "configs" / "wam_cpu.toml")
    p.add_argument("--samples", type=int, help="training samples per row (steps x batch); default the WAM config's")
    p.add_argument("--lerobot-batch-size", type=int, default=32, help="batch of the LeRobot rows")
    p.add_argument("--episodes", type=int, default=50, help="closed-loop episodes per row")
    p.add_argument("--seed", type=int, default=1000, help="first env reset seed")
    p.add_argument(
        "--env",
        action="append",
        help="gymnasium env id or module:id to evaluate every row in; repeat for several (a multi-task "
        "dataset's tasks), each with --episodes episodes; default prowam/PickPlace-v0",
    )
    p.add_argument(
        "--env-kwargs",
        help="every env's constructor arguments as a JSON object, e.g. '{\"image_size\": 128}' for Meta-World "
        "frames resized as the dataset's were",
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="train and evaluate nothing: print the table of the rows finished so far and name the others",
    )
    p.add_argument(
        "--records",
        type=Path,
        help="copy every finished row's record (its results, not its checkpoints) to RECORDS/<row>/",
    )
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--n-action-steps", type=int, help="prowam rows: actions executed per chunk (default the run's)")
    p.add_argument(
        "--gripper-min-hold",
        type=int,
        default=0,
        metavar="N",
        help="ProWAM rows in the anchor frame: roll out with ProWAMPolicy(gripper_min_hold=N) (prowam eval's "
        "--gripper-min-hold) into closed_loop*_holdN.json, beside the rollouts without it; the LeRobot rows "
        "are rolled out as they are",
    )
    return p.parse_args(argv)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _timed(out: Path, fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run fn and add its wall time to OUT/train_time.json (one entry per training segment).

    A segment is marked open while it runs. One that never closed (the process was killed, a
    working session ended) is closed on the next call at the time of the newest file the row
    wrote since it started (its last checkpoint or log line), and listed under ``estimated``.
    """
    path = out / "train_time.json"
    record = json.loads(path.read_text()) if path.is_file() else {}
    segments: list[float] = record.get("segments", [])
    estimated: list[int] = record.get("estimated", [])
    if "open_since" in record:
        started = float(record["open_since"])
        written = [f.stat().st_mtime for f in out.rglob("*") if f.is_file() and f != path]
        end = max([w for w in written if w >= started], default=started)
        estimated.append(len(segments))
        segments.append(end - started)

    def save(**extra: Any) -> None:
        keep = {"estimated": estimated} if estimated else {}
        _write_json(path, {"segments": segments, "total_s": sum(segments), **keep, **extra})

    start = time.time()
    save(open_since=start)
    result = fn(*args, **kwargs)
    segments.append(time.time() - start)
    save()
    return result


def train_progress_row(args: argparse.Namespace, row: str, spec: WAMRow, out: Path) -> Path:
    """The row's own stage-1 run: ``--progress``'s config with ``spec.progress`` changed, its held-out episodes."""
    from prowam_data.tomlconfig import from_table
    from prowam_model.checkpoint import last_checkpoint
    from prowam_model.progress.ss_dtpe import SSDTPEConfig
    from prowam_model.progress.train import TrainConfig, train_progress

    base = json.loads((args.progress / "config.json").read_text())
    model_cfg = SSDTPEConfig.from_dict({**base["model"], **spec.progress})
    train_cfg = from_table(TrainConfig, {**base["train"], "val_episodes": base["val_episodes"]})
    run = out / "progress"
    ckpt = last_checkpoint(run) if run.exists() else None
    if ckpt is None or int(ckpt.name) < train_cfg.steps:
        print(f"[{row}] stage 1 with {spec.progress}, {train_cfg.steps} steps", flush=True)
        _timed(out, train_progress, args.dataset, run, model_cfg, train_cfg, resume=ckpt is not None, progress=True)
    return run


def wam_configs(path: Path, spec: WAMRow, steps: int, batch: int, seed: int) -> tuple[Any, Any]:
    """(WAMConfig, WAMTrainConfig) of a row: the ``--wam-config`` file with the row's switches and budget."""
    from prowam_model.wam.train import load_wam_config

    model_cfg, train_cfg = load_wam_config(path)
    train_cfg = dataclasses.replace(train_cfg, steps=steps, batch_size=batch, seed=seed)
    hpim = dataclasses.replace(model_cfg.hpim, **spec.hpim)
    return dataclasses.replace(model_cfg, variant=spec.variant, hpim=hpim, **spec.model), train_cfg


def share_autoencoder(args: argparse.Namespace, row: str, model_cfg: Any, run: Path) -> None:
    """Copy into ``run`` a frozen autoencoder another row of this table fitted with the same config on
    the same training episodes: refitting it would give the same weights (same frames, seed and
    config), so the rows share the latent and each saves the fit's minutes."""
    import shutil

    from prowam_model.wam.latents import load_autoencoder

    if model_cfg.latent != "autoencoder" or (run / "autoencoder").is_dir():
        return
    train_ids = [int(i) for i in json.loads((args.progress / "split.json").read_text())["train"]]
    for other in sorted(args.out.glob("*/run/autoencoder/config.json")):
        folder = other.parent
        saved = json.loads(other.read_text())
        if saved.get("train_episodes") != train_ids:
            continue
        if load_autoencoder(folder, model_cfg.autoencoder, model_cfg.image_size) is not None:
            run.mkdir(parents=True, exist_ok=True)
            shutil.copytree(folder, run / "autoencoder")
            print(f"[{row}] the autoencoder fitted for {folder.parent.parent.name}", flush=True)
            return


def train_wam_row(args: argparse.Namespace, row: str, steps: int, batch: int, out: Path) -> Path:
    from prowam_model.checkpoint import last_checkpoint
    from prowam_model.wam.train import train_wam

    spec = ALL_WAM_ROWS[row]
    progress = train_progress_row(args, row, spec, out) if spec.progress else args.progress
    model_cfg, train_cfg = wam_configs(args.wam_config, spec, steps, batch, args.train_seed)
    run = out / "run"
    ckpt = last_checkpoint(run) if run.exists() else None
    if ckpt is None or int(ckpt.name) < steps:
        if ckpt is None:
            share_autoencoder(args, row, model_cfg, run)
        resume = ckpt is not None
        if run.exists() and not resume:  # nothing to resume: a run that died before its first checkpoint
            import shutil

            for path in run.iterdir():  # all but a fitted autoencoder (train_wam reuses one of the same config)
                if path.name != "autoencoder":
                    shutil.rmtree(path) if path.is_dir() else path.unlink()
            resume = (run / "autoencoder").is_dir()  # start from step 0 with that autoencoder
        print(f"[{row}] training {steps} steps x {batch}" + (f", resuming at {ckpt.name}" if ckpt else ""), flush=True)
        _timed(out, train_wam, args.dataset, run, progress, model_cfg, train_cfg, resume=resume, progress=True)
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    by_step = {r["step"]: r["total"] for r in rows}  # a resumed run logs some steps twice: keep the last
    (out / "loss.csv").write_text("step,loss\n" + "".join(f"{s},{v}\n" for s, v in sorted(by_step.items())))
    return run


def _lerobot_done(train_dir: Path, steps: int) -> bool:
    last = train_dir / "checkpoints" / "last"
    return last.exists() and int(last.resolve().name) >= steps


def train_lerobot_row(
    args: argparse.Namespace, row: str, steps: int, batch: int, train_ids: list[int], out: Path
) -> Path:
    train_dir = out / "train"
    if not _lerobot_done(train_dir, steps):
        last = train_dir / "checkpoints" / "last"
        cmd = [str(Path(sys.executable).parent / "lerobot-train")]
        if last.exists():
            start = int(last.resolve().name)
            cmd += ["--resume=true", f"--config_path={last / 'pretrained_model' / 'train_config.json'}"]
        else:
            start = 0
            if train_dir.exists():
                import shutil

                shutil.rmtree(train_dir)  # died before its first checkpoint
            cmd += [
                *LEROBOT_ROWS[row],
                *COMMON_LEROBOT,
                "--dataset.repo_id=local/closed_loop_table",
                f"--dataset.root={args.dataset.resolve()}",
                f"--dataset.episodes=[{','.join(map(str, train_ids))}]",
                f"--output_dir={train_dir}",
                f"--steps={steps}",
                f"--batch_size={batch}",
                f"--seed={args.train_seed}",
                f"--save_freq={max(1, steps // 4)}",
                "--log_freq=50",
                "--num_workers=1",
            ]
        print(
            f"[{row}] lerobot-train {steps} steps x {batch}" + (f", resuming at {start}" if start else ""), flush=True
        )
        log = out / f"train_{start:06d}.log"
        with log.open("w") as f:
            _timed(out, subprocess.run, cmd, stdout=f, stderr=subprocess.STDOUT, check=True)
    write_lerobot_loss(out)
    return train_dir


def write_lerobot_loss(out: Path) -> None:
    """loss.csv from lerobot-train's log lines ("step:... loss:..." every log_freq steps, per segment)."""
    by_step: dict[int, float] = {}
    for log in sorted(out.glob("train_*.log")):
        step = int(log.stem.split("_")[1])
        for line in log.read_text(errors="replace").splitlines():
            m = re.search(r"\bstep:\S+ .*\bloss:([0-9.eE+-]+)", line)
            if m:
                step += 50
                by_step[step] = float(m.group(1))
    (out / "loss.csv").write_text("step,loss\n" + "".join(f"{s},{v}\n" for s, v in sorted(by_step.items())))


def offline_row(args: argparse.Namespace, run: Path, out: Path) -> dict[str, Any]:
    """``prowam eval RUN DS``'s metrics of a ProWAM row on its held-out episodes, kept in OUT/<row>/offline.json."""
    path = out / "offline.json"
    if not path.is_file():
        from prowam_model.wam.eval import evaluate_wam

        m = evaluate_wam(run, args.dataset, out=out / "offline", stride=args.offline_stride, seed=args.seed)
        learned = json.loads((run / "config.json").read_text())["model"]["hpim"]["gate"] == "learned"
        # a fixed d_t (no HPIM, or gate "one" / "zero") has no AUROC worth reporting
        gate = m["gate"].get("auroc") if learned and m["gate"].get("available", True) else None
        action = m["action"]
        keep = {"action_l1": action["l1"], "action_l1_by_step": action["l1_by_step"], "gate_auroc": gate}
        _write_json(path, {**keep, "episodes": m["episodes"], "frame_stride": args.offline_stride})
    return json.loads(path.read_text())


def closed_loop_file(out: Path, env_id: str, hold: int = 0) -> Path:
    """OUT/<row>/closed_loop.json for the sample task, closed_loop_<env>.json for any other env; with a
    gripper hold of N ticks, closed_loop[_<env>]_holdN.json."""
    import prowam_env

    suffix = f"_hold{hold}" if hold else ""
    if env_id == prowam_env.ENV_ID:
        return out / f"closed_loop{suffix}.json"
    return out / f"closed_loop_{re.sub(r'[^A-Za-z0-9.-]+', '_', env_id)}{suffix}.json"


def row_hold(args: argparse.Namespace, row: str) -> int:
    """The gripper hold a row is rolled out with: ``--gripper-min-hold`` for the ProWAM rows, 0 for LeRobot's."""
    return int(args.gripper_min_hold) if row in ALL_WAM_ROWS else 0


def evaluate_row(args: argparse.Namespace, row: str, model: Path, out: Path, env_id: str) -> dict[str, Any]:
    hold = row_hold(args, row)
    path = closed_loop_file(out, env_id, hold)
    if path.is_file():
        return json.loads(path.read_text())
    from prowam_env.rollout import rollout
    from prowam_model.wam.closed_loop import make_env, parse_env_kwargs

    if row in ALL_WAM_ROWS:
        from prowam_model.wam.policy import ProWAMPolicy

        policy: Any = ProWAMPolicy.from_run(
            model, n_action_steps=args.n_action_steps, seed=args.seed, gripper_min_hold=hold
        )
        params = sum(p.numel() for p in policy.model.wam.parameters() if p.requires_grad)
    else:
        from prowam_env.lerobot_policy import LeRobotPolicy

        policy = LeRobotPolicy(model, seed=args.seed)
        params = policy.parameters
    env_kwargs = parse_env_kwargs(args.env_kwargs)
    env = make_env(env_id, env_kwargs)
    try:
        print(f"[{row}] closed loop in {env_id}, {args.episodes} episodes from seed {args.seed}", flush=True)
        result = rollout(env.unwrapped, policy, args.episodes, args.seed, progress=True).to_dict()
    finally:
        env.close()
        getattr(policy, "close", lambda: None)()  # a ProWAM policy's background sampler, if any
    result["trainable_parameters"] = int(params)
    result["env"], result["env_kwargs"] = env_id, env_kwargs
    result["gripper_min_hold"] = hold
    _write_json(path, result)
    return result


def recorded(out: Path, name: str, envs: list[str], hold: int = 0) -> bool:
    """Whether OUT/<row> holds the row's record: its closed-loop result in every env (and, for a ProWAM
    row, its offline metrics). A recorded row is finished without its checkpoints: the record
    (``RECORD_FILES``) is what the table reads, so a table can go on from records kept elsewhere."""
    offline = name not in ALL_WAM_ROWS or (out / "offline.json").is_file()
    return offline and all(closed_loop_file(out, e, hold).is_file() for e in envs)


# A row's record: what the table reads of a finished row (a few kB; the checkpoints are not needed).
RECORD_FILES = ("closed_loop*.json", "offline.json", "train_time.json", "loss.csv")


def copy_records(row_dir: Path, dest: Path) -> None:
    """A finished row's record files from its folder to ``dest`` (nothing to do if they are the same)."""
    import shutil

    if row_dir.resolve() == dest.resolve():
        return
    dest.mkdir(parents=True, exist_ok=True)
    for pattern in RECORD_FILES:
        for f in row_dir.glob(pattern):
            shutil.copy2(f, dest / f.name)


def table(rows: list[dict[str, Any]]) -> str:
    """One line per row and env (an env column when the rows were evaluated in several)."""
    from prowam_model.wam.analysis import failure_stages

    several = len({r.get("env") for r in rows}) > 1
    # one column per stage while every row has the same stages, else S_1 / ... / S_K of each row in one column
    n_stages = {len(r["stage_completion"]) for r in rows}
    same = len(n_stages) == 1
    s_head = " | ".join(f"S_{k}" for k in range(1, max(n_stages) + 1)) if same else "S_1 / ... / S_K"
    head = (
        "| row | " + ("env | " if several else "") + "flags | samples (steps x batch) | success [95% Wilson] "
        f"| {s_head} | failed at (trials by the first stage not completed) | mean length | train wall "
        "| trainable params | held-out L1 (step 1 / last) | gate AUROC |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lo, hi = r["success_ci95"]
        s = [r["stage_completion"][f"S_{k}"] for k in range(1, len(r["stage_completion"]) + 1)]
        s_cells = " | ".join(f"{v:.2f}" for v in s) if same else " / ".join(f"{v:.2f}" for v in s)
        failed = failure_stages(r["per_episode"], r["stage_names"]) if "per_episode" in r else {}
        failed_cell = ", ".join(f"{name} {n}" for name, n in failed.items() if n) or "-"
        off = r.get("offline")
        l1 = (
            f"{off['action_l1']:.4f} ({off['action_l1_by_step'][0]:.4f} / {off['action_l1_by_step'][-1]:.4f})"
            if off
            else "-"
        )
        auroc = f"{off['gate_auroc']:.3f}" if off and off.get("gate_auroc") is not None else "-"
        lines.append(
            f"| {r['row']} | "
            + (f"{r.get('env')} | " if several else "")
            + f"{r['flags'] or '-'} | {r['steps'] * r['batch']} ({r['steps']} x {r['batch']}) | "
            f"{r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | {s_cells} | {failed_cell} | "
            f"{r['mean_steps']:.1f} | {r['train_wall_s'] / 60:.0f} min | {r['trainable_parameters'] / 1e6:.2f} M | "
            f"{l1} | {auroc} |"
        )
    papers = dict.fromkeys(f"- {r['row']}: {r['paper']}" for r in rows)
    lines += ["", *papers]  # where each row stands in the paper
    return "\n".join(lines)


def plot_losses(out: Path, names: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name in names:
        csv = out / name / "loss.csv"
        if not csv.is_file():
            continue
        pts = [line.split(",") for line in csv.read_text().splitlines()[1:] if line]
        if pts:
            ax.plot([int(s) for s, _ in pts], [float(v) for _, v in pts], label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (each row's own objective)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss_curves.png", dpi=120)
    plt.close(fig)


def expand_rows(rows: str) -> list[str]:
    """``--rows``: comma-separated names, ``ablations`` standing for every ablation row, each name once."""
    names = [n for r in rows.split(",") if r for n in (ABLATION_ROWS if r == "ablations" else [r])]
    return list(dict.fromkeys(names))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from prowam_model.wam.train import load_wam_config

    names = expand_rows(args.rows)
    unknown = [r for r in names if r not in ALL_WAM_ROWS and r not in LEROBOT_ROWS]
    if unknown:
        known = [*ALL_WAM_ROWS, *LEROBOT_ROWS, "ablations"]
        print(f"closed_loop_table: unknown rows {unknown}; known: {known}", file=sys.stderr)
        return 2
    split = json.loads((args.progress / "split.json").read_text())
    train_ids = [int(i) for i in split["train"]]
    _, wam_train = load_wam_config(args.wam_config)
    samples = args.samples or wam_train.steps * wam_train.batch_size
    import prowam_env

    envs = list(dict.fromkeys(args.env or [prowam_env.ENV_ID]))
    args.out.mkdir(parents=True, exist_ok=True)
    results, pending = [], []
    for name in names:
        out = args.out / name
        batch = wam_train.batch_size if name in ALL_WAM_ROWS else args.lerobot_batch_size
        steps = math.ceil(samples / batch)
        done = recorded(out, name, envs, row_hold(args, name))
        if args.report or done:
            if not done:
                pending.append(name)
                continue
            model = out  # finished: evaluate_row reads its closed_loop files, nothing is loaded
            offline = json.loads((out / "offline.json").read_text()) if (out / "offline.json").is_file() else None
        elif name in ALL_WAM_ROWS:
            out.mkdir(exist_ok=True)
            model = train_wam_row(args, name, steps, batch, out)
            offline = offline_row(args, model, out)
        else:
            out.mkdir(exist_ok=True)
            model = train_lerobot_row(args, name, steps, batch, train_ids, out)
            offline = None
        flags = (
            ALL_WAM_ROWS[name].flags()
            if name in ALL_WAM_ROWS
            else " ".join(f.removeprefix("--policy.") for f in LEROBOT_ROWS[name][1:])
        )
        if hold := row_hold(args, name):
            flags = f"{flags} gripper_min_hold={hold}".strip()
        wall = (
            json.loads((out / "train_time.json").read_text())["total_s"] if (out / "train_time.json").is_file() else 0.0
        )
        for env_id in envs:
            result = evaluate_row(args, name, model, out, env_id)
            results.append(
                {"row": name, "flags": flags, "steps": steps, "batch": batch, "train_wall_s": wall,
                 "offline": offline, "paper": ALL_WAM_ROWS[name].paper if name in ALL_WAM_ROWS else "stock LeRobot",
                 **result, "env": env_id}
            )  # fmt: skip
            where = f" in {env_id}" if len(envs) > 1 else ""
            print(f"[{name}] success{where} {result['success_rate']:.2f} {result['stage_completion']}", flush=True)
        if args.records:  # as each row finishes, so a table stopped later keeps what it finished
            copy_records(out, args.records / name)
    text = table(results) if results else "(no row finished yet)"
    if args.report:
        print(text + (f"\n\nnot finished: {', '.join(pending)}" if pending else ""))
        return 0
    (args.out / "table.md").write_text(text + "\n")
    _write_json(args.out / "table.json", [{k: v for k, v in r.items() if k != "per_episode"} for r in results])
    plot_losses(args.out, names)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
