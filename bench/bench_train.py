"""Stage-1 training speed and memory: frames/s of optimizer progress and peak memory, CPU preset, sample data.

Builds the sample dataset as scripts/quickstart.sh does (ingest the MCAP sample, then
label-prefix; skipped with ``--dataset``) and trains SS-DTPE with the CPU preset
(configs/progress_cpu.toml: B = 8 rows, W = 16 frames) for ``--steps`` steps through
``train_progress``, each configuration in its own process(es):

- fp32, one process (plain ``prowam train``);
- bf16 autocast, one process;
- fp32, ``--nproc`` processes under torchrun on the same global batch (gloo on CPU).

The limit they are compared against is the bare step: forward + backward + AdamW on one
pre-collated window, repeated (no window collation, logging or checkpoints), in one
process, fp32. Frames/s = steps x B x W / wall time of the step loop (setup excluded). Every
process runs ``--threads`` torch threads (default 1, what torchrun gives each rank), so
one process uses one core and ``--nproc`` processes use ``--nproc`` cores.
Peak memory: the peak RSS of each training process (which holds the decoded frames and
the text encoder too), and CUDA max allocated on a GPU. A figure printer, not a test.

    .venv/bin/python bench/bench_train.py                     # 40 steps, 2 processes
    .venv/bin/python bench/bench_train.py --steps 100 --device cuda --nproc 1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"


def build_sample(out: Path) -> Path:
    """The labeled sample dataset, as scripts/quickstart.sh builds it (in a child process: its memory is not ours)."""
    prowam = [sys.executable, "-m", "prowam_cli"]
    mapping = SAMPLE / "mapping.toml"
    ingest = [*prowam, "ingest", str(SAMPLE / "mcap"), "--mapping", str(mapping), "--out", str(out)]
    subprocess.run(ingest, check=True, stdout=subprocess.DEVNULL)
    subprocess.run([*prowam, "label-prefix", str(out)], check=True, stdout=subprocess.DEVNULL)
    return out


def peak_memory_mb(device: str) -> tuple[float, float | None]:
    """(peak RSS of this process in MiB, CUDA max allocated in MiB or None)."""
    import torch

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    cuda = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
    return rss, cuda


def worker(args: argparse.Namespace) -> None:
    """One configuration in this process (one rank of it under torchrun); writes OUT/rank<r>.json."""
    import torch

    from prowam_model import distributed as dist
    from prowam_model.progress.train import load_config, train_progress

    torch.set_num_threads(args.threads)

    model_cfg, train_cfg = load_config(None)  # the CPU preset
    train_cfg = dataclasses.replace(
        train_cfg, steps=args.steps, checkpoint_every=args.steps, log_every=10, precision=args.precision, restarts=1
    )  # one run: the step loop is what is timed, whatever restarts a config sets
    frames_per_step = train_cfg.batch_size * train_cfg.window
    rank = int(os.environ.get("RANK", "0"))
    if args.bare:
        loop_s = bare_step(args, model_cfg, train_cfg)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / "run"
            if dist.launched():  # every rank must write into the same run directory
                run = Path(args.worker) / "run"
            loop_s = train_progress(args.dataset, run, model_cfg, train_cfg, device=args.device).loop_s
    rss, cuda = peak_memory_mb(args.device)
    figures = {
        "rank": rank,
        "frames_per_s": args.steps * frames_per_step / loop_s,
        "step_ms": 1000 * loop_s / args.steps,
        "rss_mb": rss,
        "cuda_mb": cuda,
        "threads": torch.get_num_threads(),
    }
    (Path(args.worker) / f"rank{rank}.json").write_text(json.dumps(figures))


def bare_step(args: argparse.Namespace, model_cfg: object, train_cfg: object) -> float:
    """Forward + backward + AdamW on one fixed window, ``steps`` times: the trainer's compute floor."""
    import torch
    from lerobot.utils.random_utils import set_seed

    from prowam_model.episodes import load_episodes
    from prowam_model.progress.data import WindowStream
    from prowam_model.progress.model import ProgressModel, task_text
    from prowam_model.progress.train import window_losses
    from prowam_model.text import load_text_encoder

    set_seed(0)
    dev = torch.device(args.device)
    episodes = load_episodes(args.dataset, None, tuple(model_cfg.image_size))
    enc = load_text_encoder(train_cfg.text_encoder)
    if not enc.learned:  # as the trainer: learned word embeddings keep the config's width
        model_cfg = dataclasses.replace(model_cfg, text_dim=enc.dim)
    text = task_text(enc, episodes, args.dataset)
    win = WindowStream(episodes, train_cfg.batch_size, train_cfg.window, 0).at(0)
    model = ProgressModel(model_cfg, episodes[0].prev_action.shape[1], text.vocab_size).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    state = model.encoder.initial_state(train_cfg.batch_size, dev)
    start = time.perf_counter()
    for _ in range(args.steps):
        parts, _ = window_losses(model, model_cfg, win, text, state, dev)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
        opt.step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start


def launch(args: argparse.Namespace, work: Path, nproc: int, precision: str, bare: bool = False) -> list[dict]:
    """Run one configuration in fresh process(es); returns each rank's figures."""
    out = Path(tempfile.mkdtemp(dir=work))
    script = [str(Path(__file__).resolve()), "--worker", str(out), "--dataset", str(args.dataset)]
    script += ["--steps", str(args.steps), "--precision", precision, "--device", args.device]
    script += ["--threads", str(args.threads)] + (["--bare"] if bare else [])
    if nproc > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", *script]
    else:
        cmd = [sys.executable, *script]
    subprocess.run(cmd, check=True)
    return [json.loads(p.read_text()) for p in sorted(out.glob("rank*.json"))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, help="a labeled dataset (default: build the sample in a temp dir)")
    parser.add_argument("--steps", type=int, default=40, help="optimizer steps per configuration")
    parser.add_argument("--nproc", type=int, default=2, help="processes of the torchrun configuration (1: skip it)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads per process (default 1, as torchrun sets)"
    )
    parser.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)  # worker
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--bare", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    with tempfile.TemporaryDirectory(prefix="bench_train_") as work:
        if args.dataset is None:
            args.dataset = build_sample(Path(work) / "dataset")
        report(args, Path(work))


def report(args: argparse.Namespace, work: Path) -> None:
    import torch

    cpu = f"{os.cpu_count()} cores {platform.machine()}"
    gpu = torch.cuda.get_device_name() if args.device.startswith("cuda") else "no GPU used"
    print(f"machine: {cpu}, {gpu}; torch {torch.__version__}; dataset {args.dataset}")
    print(f"stage 1 CPU preset (B = 8 rows x W = 16 frames = 128 frames per step), {args.steps} steps each\n")
    runs = [("bare step, fp32, 1 process (limit)", 1, "fp32", True), ("train, fp32, 1 process", 1, "fp32", False)]
    runs.append(("train, bf16 autocast, 1 process", 1, "bf16", False))
    if args.nproc > 1:
        runs.append((f"train, fp32, {args.nproc} processes (torchrun)", args.nproc, "fp32", False))
    rows = []
    for name, nproc, precision, bare in runs:
        figures = launch(args, work, nproc, precision, bare)
        rank0 = figures[0]
        rss = max(f["rss_mb"] for f in figures)
        cuda = rank0["cuda_mb"]
        rows.append((name, rank0["frames_per_s"], rank0["step_ms"], rss, cuda, rank0["threads"]))
    limit = rows[0][1]
    print(f"{'configuration':46s} {'frames/s':>9s} {'ms/step':>8s} {'vs limit':>8s} {'peak RSS':>12s}  threads")
    for name, fps, ms, rss, cuda, threads in rows:
        mem = f"{rss:7.0f} MiB" + (f" (CUDA {cuda:.0f} MiB)" if cuda is not None else "")
        print(f"{name:46s} {fps:9.0f} {ms:8.1f} {fps / limit:8.2f} {mem:>12s}  {threads}/process")
    print("\npeak RSS is per process (the largest rank's for torchrun); it includes the decoded frames and MiniLM")


if __name__ == "__main__":
    main()
