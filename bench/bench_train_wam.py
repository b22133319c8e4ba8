"""Stage-2 training speed and memory: frames/s of optimizer progress and peak memory, CPU preset.

Needs a labeled dataset and a stage-1 run (what scripts/quickstart.sh leaves in runs/sample).
Times ``--steps`` optimizer steps of the WAM + HPIM with the default config
(configs/wam_cpu.toml: B = 32 frames, 4 layers, width 128) in this process, after
``--warmup`` steps:

- ``step``: collate + forward + backward + clip + AdamW, as ``train_wam`` runs it;
- ``bare step``: forward + backward + AdamW on one pre-collated batch (the limit: no data work).

Frames/s = steps x B / wall time. Peak memory: this process's peak RSS (it holds the decoded
frames, the Z_t cache and the text encoder) and CUDA max allocated on a GPU. With
``--device cuda --precision bf16`` the forward runs under bf16 autocast. The default latent (the
frozen autoencoder) is fitted before stage 2: ``--run RUN2`` takes the one a stage-2 run fitted
(``RUN2/autoencoder/``, same config), else it is fitted first (minutes, not timed) into ``--run``.
A figure printer, not a test.

    .venv/bin/python bench/bench_train_wam.py runs/sample/dataset runs/sample/progress --run runs/sample/wam
    .venv/bin/python bench/bench_train_wam.py DS RUN1 --device cuda --precision bf16 --steps 50
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, nargs="?", default=REPO / "runs" / "sample" / "dataset")
    p.add_argument("progress", type=Path, nargs="?", default=REPO / "runs" / "sample" / "progress")
    p.add_argument("--config", type=Path, default=REPO / "configs" / "wam_cpu.toml")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--run", type=Path, default=REPO / "runs" / "sample" / "wam",
                   help="a stage-2 run whose fitted autoencoder to use (fitted into it when it has none)")  # fmt: skip
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    import dataclasses

    from prowam_model.progress.model import load_progress_run
    from prowam_model.wam.data import FrameSampler, attach_latents, collate, prepare, wam_frames
    from prowam_model.wam.joint_wam import JointWAM
    from prowam_model.wam.model import ProWAM
    from prowam_model.wam.train import fit_latent_encoder, load_wam_config

    dev = torch.device(args.device)
    model_cfg, train_cfg = load_wam_config(args.config)
    p_config, progress, _ = load_progress_run(args.progress)
    data, text = prepare(args.dataset, p_config, progress)
    model_cfg = dataclasses.replace(model_cfg, image_size=progress.encoder.cfg.image_size)
    eps = [e for e in data.episodes if e.base.episode_index in set(p_config["train_episodes"])]
    mean_length = sum(e.length for e in eps) / len(eps)
    pc = progress.encoder.cfg
    wam = JointWAM(model_cfg, eps[0].action.shape[1], eps[0].state.shape[1], pc.text_dim, pc.hidden,
                   pc.progress_tokens)  # fmt: skip
    if model_cfg.latent == "autoencoder":  # the frozen latent: the run's fitted one (or fit it there), cached
        frames = wam_frames(args.dataset, eps, data.image_key, model_cfg.image_size)
        fit_latent_encoder(args.run, wam, frames, [e.base.episode_index for e in eps], progress=False)
        attach_latents(eps, frames, wam.latents)
        del frames
    model = ProWAM(progress, wam).to(dev)
    opt = torch.optim.AdamW(model.wam.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    sampler = FrameSampler(eps, train_cfg.batch_size, train_cfg.seed)
    model.train()

    def step(i: int, fixed: object | None = None) -> None:
        batch = fixed if fixed is not None else collate(eps, sampler.at(i), model_cfg, text, progress, mean_length)
        batch = batch.to(dev)  # type: ignore[union-attr]
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=args.precision == "bf16"):
            out = model.wam(batch)
        opt.zero_grad(set_to_none=True)
        out.loss.float().backward()
        torch.nn.utils.clip_grad_norm_(model.wam.parameters(), train_cfg.grad_clip)
        opt.step()

    def timed(fixed: object | None) -> float:
        for i in range(args.warmup):
            step(i, fixed)
        if dev.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        for i in range(args.steps):
            step(args.warmup + i, fixed)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    full = timed(None)
    cuda_full = torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda" else None
    fixed = collate(eps, sampler.at(0), model_cfg, text, progress, mean_length)
    bare = timed(fixed)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    b = train_cfg.batch_size
    n_params = sum(p.numel() for p in model.wam.parameters())
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, device {args.device}, "
          f"precision {args.precision}, torch threads {torch.get_num_threads()}")  # fmt: skip
    print(f"stage 2 {model_cfg.variant}: {n_params / 1e6:.2f} M trainable parameters, B = {b} frames, "
          f"{model_cfg.layers} layers, width {model_cfg.dim}, H_a {model_cfg.action_horizon}")  # fmt: skip
    print(f"step (collate + fwd + bwd + AdamW): {1000 * full / args.steps:8.1f} ms  = {args.steps * b / full:7.1f} "
          f"frames/s")  # fmt: skip
    print(f"bare step (one pre-collated batch): {1000 * bare / args.steps:8.1f} ms  = {args.steps * b / bare:7.1f} "
          f"frames/s  -> data work is {max(0.0, 1 - bare / full):.0%} of a step")  # fmt: skip
    mem = f"peak RSS {rss:.0f} MB"
    if cuda_full is not None:
        mem += f", CUDA max allocated {cuda_full:.0f} MiB"
    print(mem)
    return 0


if __name__ == "__main__":
    sys.exit(main())
