"""Stage 2 under torchrun (2 CPU processes, gloo) equals one process on the same global batch.

Both runs go through torchrun (the reference with one process), so both compute the frozen
SS-DTPE's Z_t with one thread, and both train in float64 (see test_distributed.py for why
float32 rounding noise is too large for an exact comparison). The steps hold frames whose
chunks and futures run past an episode's end, unevenly split across the two ranks, so a
per-rank mean instead of the global masked mean would move the parameters.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from wam_helpers import tiny_stage1

from prowam_model.episodes import load_episodes
from prowam_model.wam.data import FrameSampler

REPO = Path(__file__).resolve().parents[3]
WAM_TOML = """
[model]
dim = 16
heads = 2
layers = 3
action_horizon = 8
future_frames = 2
frame_stride = 8
image_size = [32, 32]
latent = "pooled_pixels"
latent_resolution = 8
latent_patch = 4

[model.hpim]
dim = 8
heads = 2

[model.flow]
infer_steps = 2

[train]
steps = 4
batch_size = 8
lr = 1e-3
warmup_steps = 0
checkpoint_every = 4
log_every = 1
precision = "fp64"
seed = 3
"""


def torchrun(nproc: int, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([*cmd, "-m", "prowam_cli", *args], capture_output=True, text=True, env=env, timeout=600)


@pytest.fixture(scope="module")
def stage1(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    # learned text: MiniLM's fp32 features depend on the thread count
    return tiny_stage1(sample_dataset, tmp_path_factory.mktemp("ddp_wam"), text_encoder="learned")


def test_two_processes_equal_one_process_for_stage_2(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    root, progress = stage1
    cfg = tmp_path / "wam.toml"
    cfg.write_text(WAM_TOML)

    # The global batches split unevenly: rank blocks differ in frames whose chunk runs past the end.
    split = json.loads((progress / "split.json").read_text())
    lengths = [e.length for e in load_episodes(root, None, (32, 32)) if e.episode_index in split["train"]]
    sampler = FrameSampler([type("E", (), {"length": n})() for n in lengths], 8, 3)  # type: ignore[list-item]

    def valid_tokens(e: int, t: int) -> int:  # valid action steps + valid future frames of one row
        return min(8, lengths[e] - t) + sum(t + k * 8 <= lengths[e] - 1 for k in (1, 2))

    counts = [[valid_tokens(e, t) for e, t in sampler.at(s)] for s in range(4)]
    assert any(sum(c[:4]) != sum(c[4:]) for c in counts)

    runs = {}
    for nproc in (1, 2):
        out = tmp_path / f"ddp{nproc}"
        res = torchrun(nproc, "train", str(root), "--stage", "wam", "--progress", str(progress), "--out", str(out),
                       "--config", str(cfg))  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        assert res.stdout.count("trained") == 1  # rank 0 alone reports
        runs[nproc] = out
    a = load_file(runs[1] / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    b = load_file(runs[2] / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == torch.float64, k
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-9, msg=k)
    log1 = [json.loads(r) for r in (runs[1] / "log.jsonl").read_text().splitlines()]
    log2 = [json.loads(r) for r in (runs[2] / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log1] == [r["step"] for r in log2] == [1, 2, 3, 4]
    for x, y in zip(log1, log2, strict=True):
        for key in ("total", "act", "vid", "gate", "grad_norm"):
            assert y[key] == pytest.approx(x[key], rel=1e-9, abs=1e-12), (x["step"], key)
