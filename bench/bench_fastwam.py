"""One training step and one inference chunk of the Fast-WAM backbone, at a chosen depth and width.

Random weights (no downloads), the pooled-pixel stand-in VAE, and an HPIM-like bias callback
(one linear per layer on the future-token states -> log(sigmoid + 1e-4)), so the float-bias
attention path is what gets timed. A training step is forward (L_act + L_vid) + backward +
AdamW step over the MoT and the callback; an inference chunk is ``--steps`` joint Euler steps,
timed without and with the KV cache (the current frame and the context computed once per chunk).
Prints the median time of ``--repeats`` runs after one warm-up, tokens/s (batch x (video +
action tokens) per forward, times the Euler steps for inference) and peak memory (CUDA
allocator peak on a GPU, process peak RSS on a CPU). A figure printer, not a test.

    .venv/bin/python bench/bench_fastwam.py                                   # tiny, CPU, float32
    .venv/bin/python bench/bench_fastwam.py --preset paper --layers 2         # paper widths, 2 layers, CPU
    .venv/bin/python bench/bench_fastwam.py --preset paper --device cuda --dtype bf16 --layers 30
    .venv/bin/python bench/bench_fastwam.py --preset paper --device cuda --dtype bf16 --layers 30 --checkpointing
"""

from __future__ import annotations

import argparse
import logging
import resource
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from prowam_model.wam.fastwam_backbone import (
    FastWAMBackbone,
    FastWAMBackboneConfig,
    build_fastwam_backbone,
)

REPO = Path(__file__).resolve().parents[1]

DTYPES = {"fp32": "float32", "float32": "float32", "bf16": "bfloat16", "bfloat16": "bfloat16"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("tiny", "paper"), default="tiny", help="widths: tiny CPU model or Fast-WAM's")
    p.add_argument("--layers", type=int, default=None, help="N_blk (default: the preset's, 2 tiny / 30 paper)")
    p.add_argument("--heads", type=int, default=None, help="attention heads (paper 24)")
    p.add_argument("--head-dim", type=int, default=None, help="head width (paper 128); video width = heads x this")
    p.add_argument("--action-width", type=int, default=None, help="d_a, action expert width (paper 1024)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=sorted(DTYPES), default=None, help="default fp32 on CPU, bf16 on CUDA")
    p.add_argument("--batch", type=int, default=None, help="batch size (default 2 tiny, 1 paper)")
    p.add_argument("--image", type=int, nargs=2, default=None, metavar=("H", "W"), help="pixels (paper 224 448)")
    p.add_argument("--frames", type=int, default=None, help="pixel frames per chunk, 1 + 4k (paper 9)")
    p.add_argument("--horizon", type=int, default=None, help="H_a (paper 32)")
    p.add_argument("--steps", type=int, default=10, help="Euler steps of the inference chunk")
    p.add_argument("--repeats", type=int, default=3, help="timed runs after one warm-up")
    p.add_argument("--checkpointing", action="store_true", help="recompute expert blocks and mixed attention")
    p.add_argument("--variant", choices=("joint", "action_only"), default="joint")
    return p.parse_args(argv)


def make_config(args: argparse.Namespace) -> FastWAMBackboneConfig:
    dtype = DTYPES[args.dtype] if args.dtype else ("bfloat16" if args.device.startswith("cuda") else "float32")
    overrides: dict[str, object] = {"device": args.device, "dtype": dtype, "vae": "pooled", "variant": args.variant}
    for name, value in (
        ("num_layers", args.layers),
        ("num_heads", args.heads),
        ("attn_head_dim", args.head_dim),
        ("action_hidden_dim", args.action_width),
        ("num_video_frames", args.frames),
        ("action_horizon", args.horizon),
        ("image_size", tuple(args.image) if args.image else None),
    ):
        if value is not None:
            overrides[name] = value
    if args.checkpointing:
        overrides.update(use_gradient_checkpointing=True, mot_checkpoint_mixed_attn=True)
    factory = FastWAMBackboneConfig.paper if args.preset == "paper" else FastWAMBackboneConfig.tiny
    return factory(**overrides)


def hpim_like_bias(model: FastWAMBackbone, num_layers: int) -> tuple[nn.Module, Callable]:
    """One Linear(D_video, 1) per layer: log(sigmoid(w_l . h) + 1e-4), (B, F)."""
    heads = nn.ModuleList(nn.Linear(model.video_expert.hidden_dim, 1) for _ in range(num_layers))
    heads = heads.to(device=model.device, dtype=model.torch_dtype)

    def bias(layer: int, h: torch.Tensor) -> torch.Tensor:
        return torch.log(torch.sigmoid(heads[layer](h)[..., 0].float()) + 1e-4)

    return heads, bias


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def peak_memory(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB (CUDA allocator peak)"
    return f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB (process peak RSS)"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    warnings.filterwarnings("ignore", message="CUDA is not available")
    logging.getLogger("lerobot").setLevel(logging.WARNING)
    cfg = make_config(args)
    device = torch.device(cfg.device)
    batch = args.batch or (1 if args.preset == "paper" else 2)
    torch.manual_seed(0)
    model = build_fastwam_backbone(cfg)
    heads, bias = hpim_like_bias(model, cfg.num_layers)
    params = [p for p in model.parameters() if p.requires_grad] + list(heads.parameters())
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-2)

    h, w = cfg.image_size
    latent_t = (cfg.num_video_frames - 1) // 4 + 1
    per_frame = (h // 16 // cfg.patch_size[1]) * (w // 16 // cfg.patch_size[2])
    tokens = latent_t * per_frame + cfg.action_horizon  # one sample's joint sequence
    g = torch.Generator().manual_seed(0)
    sample = {
        "video": torch.rand(batch, 3, cfg.num_video_frames, h, w, generator=g).to(device),
        "action": torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g).to(device),
        "context": torch.randn(batch, 16, cfg.text_dim, generator=g).to(device),
        "context_mask": torch.ones(batch, 16, dtype=torch.bool, device=device),
    }

    def train_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        out = model.losses(sample, future_bias=bias)
        out["loss"].backward()
        optimizer.step()

    def infer_chunk(kv_cache: bool = True) -> None:
        model.infer_chunk(
            sample["video"][:, :, 0],
            sample["context"],
            sample["context_mask"],
            action_horizon=cfg.action_horizon,
            num_video_frames=cfg.num_video_frames,
            future_bias=bias,
            num_inference_steps=args.steps,
            seed=0,
            kv_cache=kv_cache,
        )

    n_params = sum(p.numel() for p in model.parameters())
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(
        f"fastwam backbone: preset={args.preset} variant={cfg.variant} layers={cfg.num_layers} "
        f"video {cfg.video_hidden_dim}w/{cfg.num_heads}h action {cfg.action_hidden_dim}w, "
        f"{n_params / 1e6:.2f} M params, batch {batch}, {cfg.image_size[0]}x{cfg.image_size[1]} x "
        f"{cfg.num_video_frames} frames -> {latent_t * per_frame} video + {cfg.action_horizon} action tokens, "
        f"{name} {cfg.dtype}{' checkpointing' if args.checkpointing else ''}"
    )
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t_train = timed(train_step, device, args.repeats)
    print(f"train step   {t_train:8.3f} s   {batch * tokens / t_train:10.0f} tokens/s   peak {peak_memory(device)}")
    model.eval()
    for kv_cache in (False, True):
        t_infer = timed(lambda kv=kv_cache: infer_chunk(kv), device, args.repeats)
        print(
            f"infer chunk  {t_infer:8.3f} s   {batch * tokens * args.steps / t_infer:10.0f} tokens/s "
            f"({args.steps} Euler steps, {'KV cache' if kv_cache else 'no cache'})   peak {peak_memory(device)}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
