"""Training under torchrun (2 CPU processes, gloo) equals one process on the same global batch.

Stage 1 end to end: a single-process run is checkpointed half-way, two processes resume
it (so rank 1 also reads rank 0's checkpoint and takes its rows' states out of it) and
must end on the single-process parameters. The run is in float64 (``precision =
"fp64"``; the two runs then agree to ~1e-15): in float32 the rounding noise on
parameters whose true gradient is 0 (attention key biases) is blown up by Adam to ~1e-5,
as large as what a real mistake moves. The helpers of ``prowam_model.distributed`` and
the loss decomposition are checked in this process. Stage 2 gets its case at the end of
this file (marked).

Sensitivity, checked by hand once by breaking train_progress: with L_temp's candidates
left local to each rank the parameters differ by 8e-5 after the four two-process steps,
with per-rank means by 2e-5 (tolerance 1e-9); without the world-size factor on the loss
Adam and clipping hide the halved gradient from the parameters (2e-11), but the logged
gradient norm, compared at rel 1e-9, halves.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from prowam_cli.main import main
from prowam_model import distributed as dist
from prowam_model.episodes import load_episodes
from prowam_model.progress.data import WindowStream
from prowam_model.progress.losses import TempKeys, _masked_mean, loss_ord, loss_sem, loss_temp
from prowam_model.progress.train import TrainConfig, load_config, train_progress, training_stream

# Window 16 over 100..118-frame episodes: steps 7 and 8 (run by two processes) hold
# episode ends (rows with 3 to 16 valid frames) and new episodes' first windows; with
# seed 1 the two ranks' shards have different valid counts there, and episode 0 on both.
TINY_TOML = """
[model]
preset = "cpu"
hidden = 16
heads = 2
ffn_mult = 2
progress_tokens = 2
mamba_state = 4
obs_channels = 8
image_size = [32, 32]
temp_dim = 8

[train]
steps = 8
batch_size = 4
window = 16
lr = 1e-3
checkpoint_every = 4
log_every = 1
precision = "fp64"
seed = 1  # steps 7 and 8: rank 0 holds 19 and 32 valid frames, rank 1 20 and 19
text_encoder = "learned"  # MiniLM's fp32 features depend on the thread count (torchrun runs 1 per rank)
"""
RESUME_AT = 4


@pytest.fixture(scope="module")
def labeled(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("distributed") / "dataset"
    shutil.copytree(sample_dataset, root)
    assert main(["label-prefix", str(root)]) == 0
    return root


def torchrun(nproc: int, *args: str) -> subprocess.CompletedProcess[str]:
    """``prowam ARGS`` in ``nproc`` CPU processes (torchrun picks a free port: --standalone)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([*cmd, "-m", "prowam_cli", *args], capture_output=True, text=True, env=env, timeout=600)


def checkpoint_tensors(run: Path, step: int | None = None) -> dict[str, torch.Tensor]:
    ckpt = run / "checkpoints" / ("last" if step is None else f"{step:06d}")
    weights = load_file(ckpt / "pretrained_model" / "model.safetensors")
    states = load_file(ckpt / "training_state" / "extra.safetensors")  # all B rows' recurrent states
    return {**weights, **states}


def test_two_processes_equal_one_process(labeled: Path, tmp_path: Path) -> None:
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML)
    model_cfg, train_cfg = load_config(cfg_path)
    single = tmp_path / "single"
    train_progress(labeled, single, model_cfg, train_cfg)

    # The steps run by two processes hold what a per-rank mean or ungathered candidates get wrong.
    split = json.loads((single / "split.json").read_text())
    episodes = [e for e in load_episodes(labeled, None, (32, 32)) if e.episode_index in split["train"]]
    stream = training_stream(episodes, train_cfg)  # the windows of the single-process run
    wins = [stream.at(s) for s in range(RESUME_AT, train_cfg.steps)]
    assert any(w.valid[:2].sum() != w.valid[2:].sum() for w in wins)  # uneven valid frames per rank
    assert all(set(w.episode[:2].tolist()) != set(w.episode[2:].tolist()) for w in wins)  # cross-rank candidates
    assert any(w.is_first[:, 0].any() for w in wins)  # an episode starts: a rank resets a row's state

    # Two processes resume the single-process run at step 4 and finish it.
    ddp = tmp_path / "ddp"
    shutil.copytree(single, ddp, symlinks=True)
    shutil.rmtree(ddp / "checkpoints" / f"{train_cfg.steps:06d}")
    (ddp / "checkpoints" / "last").unlink()
    (ddp / "checkpoints" / "last").symlink_to(f"{RESUME_AT:06d}")
    log_rows = (single / "log.jsonl").read_text().splitlines()
    (ddp / "log.jsonl").write_text("\n".join(log_rows[:RESUME_AT]) + "\n")
    res = torchrun(
        2, "train", str(labeled), "--stage", "progress", "--out", str(ddp), "--config", str(cfg_path), "--resume"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("trained") == 1  # rank 0 alone reports

    expected, got = checkpoint_tensors(single), checkpoint_tensors(ddp)
    assert expected.keys() == got.keys()
    before = checkpoint_tensors(single, RESUME_AT)
    moved = max((expected[k] - before[k]).abs().max().item() for k in expected)
    assert moved > 1e-3  # the last four steps changed the parameters by far more than the tolerance
    for k in expected:
        assert expected[k].dtype == torch.float64, k
        torch.testing.assert_close(got[k], expected[k], rtol=0, atol=1e-9, msg=k)
    # the log of the two-process steps holds the global batch's losses, written once
    single_log = [json.loads(r) for r in log_rows]
    ddp_log = [json.loads(r) for r in (ddp / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in ddp_log] == [r["step"] for r in single_log]
    for a, b in zip(single_log[RESUME_AT:], ddp_log[RESUME_AT:], strict=True):
        for key in ("total", "sem", "ord", "temp", "grad_norm"):
            assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12), (a["step"], key)


def test_restarts_under_two_processes_equal_one_process(labeled: Path, tmp_path: Path) -> None:
    """restarts = 2 under torchrun: the same candidates, scores (the scoring windows' global losses) and pick."""
    cfg_path = tmp_path / "restarts.toml"
    cfg_path.write_text(TINY_TOML + "restarts = 2\nrestart_score_windows = 3\n")
    args = ["train", str(labeled), "--stage", "progress", "--config", str(cfg_path), "--steps", "4"]
    assert main([*args, "--out", str(tmp_path / "single")]) == 0
    res = torchrun(2, *args, "--out", str(tmp_path / "ddp"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("kept restart seed") == 1  # rank 0 alone reports
    single, ddp = (json.loads((tmp_path / r / "restarts.json").read_text()) for r in ("single", "ddp"))
    assert single["kept_seed"] == ddp["kept_seed"] and len(single["candidates"]) == 2
    for a, b in zip(single["candidates"], ddp["candidates"], strict=True):
        assert a["seed"] == b["seed"] and b["score"] == pytest.approx(a["score"], rel=1e-9)
    expected, got = checkpoint_tensors(tmp_path / "single"), checkpoint_tensors(tmp_path / "ddp")
    for k in expected:
        torch.testing.assert_close(got[k], expected[k], rtol=0, atol=1e-9, msg=k)


def _share_mean(count: int):  # noqa: ANN202
    """A rank's share of a global masked mean (what global_masked_mean differentiates), for a global count."""
    return lambda values, keep: torch.where(keep, values, torch.zeros_like(values)).sum() / max(count, 1)


def test_loss_shares_sum_to_the_global_batch_loss() -> None:
    gen = torch.Generator().manual_seed(0)
    n, half = 24, 12
    u = torch.nn.functional.normalize(torch.randn(n, 5, generator=gen), dim=-1).requires_grad_()
    episode = torch.tensor([0] * 8 + [1] * 4 + [2] * 6 + [0] * 6)  # episode 0 on both ranks
    t = torch.cat([torch.arange(8), torch.arange(4), torch.arange(6), torch.arange(8, 14)])
    r = t.float() / 14
    valid = torch.ones(n, dtype=torch.bool)
    valid[[3, 10, 11, 20]] = False  # rank 0 keeps 10 frames, rank 1 keeps 11
    args = (0.1, 2, 0.2)
    full = loss_temp(u, episode, t, r, valid, *args)
    (g_full,) = torch.autograd.grad(full, u)
    keys = TempKeys(u, episode, t, r, valid)  # what all_gather_cat gives every rank
    anchors = int(loss_temp(u, episode, t, r, valid, *args, mean=lambda v, keep: keep.sum()))  # global count
    halves = [slice(0, half), slice(half, n)]
    parts = [
        loss_temp(u[s], episode[s], t[s], r[s], valid[s], *args, keys=keys, mean=_share_mean(anchors)) for s in halves
    ]
    assert sum(parts).item() == pytest.approx(full.item(), rel=1e-6)
    (g_shares,) = torch.autograd.grad(sum(parts), u)
    torch.testing.assert_close(g_shares, g_full)
    # without the other rank's frames as candidates the loss is another one
    local = [loss_temp(u[s], episode[s], t[s], r[s], valid[s], *args, mean=_share_mean(anchors)) for s in halves]
    assert abs(sum(local).item() - full.item()) > 1e-3

    # L_sem and L_ord: shares over the global count sum to the global mean; averaging per-rank means does not
    logits = torch.randn(n, 4, generator=gen)
    target = torch.softmax(torch.randn(n, 4, generator=gen), -1)
    mask = torch.ones(n, 4, dtype=torch.bool)
    full_sem = loss_sem(logits, target, mask, valid)
    count = int(valid.sum())
    shared = sum(loss_sem(logits[s], target[s], mask[s], valid[s], mean=_share_mean(count)) for s in halves)
    assert shared.item() == pytest.approx(full_sem.item(), rel=1e-6)
    averaged = sum(loss_sem(logits[s], target[s], mask[s], valid[s]) for s in halves) / 2
    assert abs(averaged.item() - full_sem.item()) > 1e-4
    s_hat = torch.randn(4, 6, generator=gen)
    pairs = torch.rand(4, 5, generator=gen) > 0.3
    ord_shares = sum(
        loss_ord(s_hat[s], pairs[s], mean=_share_mean(int(pairs.sum()))) for s in (slice(0, 2), slice(2, 4))
    )
    assert ord_shares.item() == pytest.approx(loss_ord(s_hat, pairs).item(), rel=1e-6)


def test_helpers_are_single_process_no_ops() -> None:
    info = dist.init_distributed("cpu")
    assert (info.rank, info.world_size, info.enabled, info.is_main) == (0, 1, False, True)
    assert dist.is_main() and dist.world_size() == 1 and dist.grad_scale() == 1.0
    x = torch.randn(3, 2, requires_grad=True)
    assert dist.all_gather_cat(x) is x and dist.all_reduce_sum(x) is x
    keep = torch.tensor([[True, False], [True, True], [False, False]])
    assert dist.global_masked_mean(x, keep).item() == pytest.approx(_masked_mean(x, keep).item())
    assert dist.broadcast_object({"a": 1}) == {"a": 1}
    assert dist.run_on_main(lambda a, b: a + b, 2, b=3) == 5
    with pytest.raises(FileExistsError, match="not empty"):
        dist.run_on_main(_raise_exists)
    assert dist.on_main(lambda: 7) == 7
    model = torch.nn.Linear(2, 2)
    assert dist.wrap_ddp(model, torch.device("cpu")) is model and dist.unwrap(model) is model
    assert dist.device_for("cuda:1", info) == torch.device("cuda:1")  # one process may name any GPU
    dist.barrier()
    dist.shutdown()


def _raise_exists() -> None:
    raise FileExistsError("run: not empty")


def test_shards_partition_the_batch_in_rank_order() -> None:
    shards = [dist.shard_rows(8, dist.DistInfo(rank=r, local_rank=r, world_size=4)) for r in range(4)]
    assert [list(s) for s in shards] == [[0, 1], [2, 3], [4, 5], [6, 7]]
    with pytest.raises(dist.DistributedError, match="batch_size = 6 is not divisible by the 4 processes"):
        dist.shard_rows(6, dist.DistInfo(rank=0, local_rank=0, world_size=4))
    with pytest.raises(dist.DistributedError, match="pass --device cuda"):
        dist.device_for("cuda:0", dist.DistInfo(rank=1, local_rank=1, world_size=2))
    assert dist.device_for("cuda", dist.DistInfo(rank=1, local_rank=1, world_size=2)) == torch.device("cuda", 1)


def test_window_stream_shards_are_the_single_process_rows(labeled: Path) -> None:
    episodes = load_episodes(labeled, None, (32, 32))
    full = WindowStream(episodes, 4, 16, seed=3)
    parts = [WindowStream(episodes, 4, 16, seed=3, rows=range(r * 2, r * 2 + 2)) for r in range(2)]
    for step in (0, 5, 9):
        a, (b0, b1) = full.at(step), (p.at(step) for p in parts)
        for name in ("images", "t", "valid", "is_first", "episode", "prefix_target"):
            torch.testing.assert_close(torch.cat([getattr(b0, name), getattr(b1, name)]), getattr(a, name))
        assert b0.tasks + b1.tasks == a.tasks


def test_bf16_autocast_trains_on_cpu(labeled: Path, tmp_path: Path) -> None:
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY_TOML.replace('precision = "fp64"', 'precision = "bf16"'))
    model_cfg, train_cfg = load_config(cfg_path)
    train_cfg = dataclasses.replace(train_cfg, steps=2, window=4, checkpoint_every=2)
    res = train_progress(labeled, tmp_path / "run", model_cfg, train_cfg)
    assert res.steps == 2 and all(torch.isfinite(torch.tensor(r["total"])) for r in res.losses)
    weights = load_file(tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert all(v.dtype == torch.float32 for v in weights.values())  # autocast: the weights stay fp32
    with pytest.raises(ValueError, match="precision = 'fp16' must be one of"):
        TrainConfig(precision="fp16")


# ----------------------------------------------------------------------------------------
# STAGE 2 HOOK (train_wam): add `test_wam_two_processes_equal_one_process` here, built as
# `test_two_processes_equal_one_process` above: one process (`train_wam(...)` in this
# process, precision fp64) against `torchrun(2, "train", DS, "--stage", "wam", ...)` on the
# same global batch, comparing the checkpoints' parameters at 1e-9.
