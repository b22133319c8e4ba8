"""Stage-1 training end to end on the sample with a tiny config: loss falls, resume is exact,
eval writes its metrics, and bad configs or unlabeled datasets fail with one line."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from prowam_cli.main import main
from prowam_model.progress.data import WindowStream
from prowam_model.progress.model import ProgressModel, TaskText
from prowam_model.progress.ss_dtpe import SSDTPEConfig
from prowam_model.progress.train import TrainConfig, train_progress

TINY = SSDTPEConfig.cpu_preset(
    hidden=16, heads=2, ffn_mult=2, progress_tokens=2, mamba_state=4, obs_channels=8, image_size=(32, 32), temp_dim=8
)
TINY_TRAIN = TrainConfig(steps=6, batch_size=2, window=4, lr=1e-3, checkpoint_every=3, log_every=1)
CONFIG_TOML = """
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
steps = 30
batch_size = 2
window = 8
lr = 3e-3
checkpoint_every = 1
log_every = 1
"""


@pytest.fixture(scope="module")
def labeled(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("progress") / "dataset"
    shutil.copytree(sample_dataset, root)
    assert main(["label-prefix", str(root)]) == 0
    return root


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")


@pytest.mark.parametrize(
    "train_cfg",
    [TINY_TRAIN, dataclasses.replace(TINY_TRAIN, memory_warmup_steps=4, action_noise_std=0.2, action_offset_std=0.3)],
    ids=["default", "warmup_noise_offset"],
)  # the second stops inside the memory warm-up and resumes across its end
def test_resume_reaches_the_same_parameters(labeled: Path, tmp_path: Path, train_cfg: TrainConfig) -> None:
    full = train_progress(labeled, tmp_path / "full", TINY, train_cfg)
    assert full.steps == 6
    part = train_progress(labeled, tmp_path / "part", TINY, train_cfg, stop_after=3)
    assert part.steps == 3 and (tmp_path / "part" / "checkpoints" / "000003").is_dir()
    resumed = train_progress(labeled, tmp_path / "part", TINY, train_cfg, resume=True)
    assert resumed.steps == 6
    a, b = weights(tmp_path / "full"), weights(tmp_path / "part")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    split = json.loads((tmp_path / "full" / "split.json").read_text())
    assert split["val"] and not set(split["val"]) & set(split["train"])
    with pytest.raises(FileExistsError, match="not empty; pass --resume"):
        train_progress(labeled, tmp_path / "full", TINY, train_cfg)


def test_restarts_keep_the_candidate_with_the_lowest_score(labeled: Path, tmp_path: Path) -> None:
    """restarts = 2 trains seeds 0 and 1 on one split, scores both on the seed-0 windows, keeps the lower."""
    from prowam_model.progress.train import restart_score

    cfg = dataclasses.replace(TINY_TRAIN, restarts=2, restart_score_windows=3)
    run = tmp_path / "run"
    res = train_progress(labeled, run, TINY, cfg)
    record = json.loads((run / "restarts.json").read_text())
    scores = {c["seed"]: c["score"] for c in record["candidates"]}
    assert sorted(scores) == [0, 1] and scores[0] != scores[1]
    kept = min(scores, key=scores.__getitem__)
    assert record["kept_seed"] == res.kept_seed == kept and res.restart_scores == scores
    splits = [json.loads((run / "restarts" / f"seed{s}" / "split.json").read_text()) for s in (0, 1)]
    assert splits[0]["val"] == splits[1]["val"] == res.val_episodes
    # the run directory is the kept candidate: weights, config (its seed) and log
    cand = run / "restarts" / f"seed{kept}"
    a, b = weights(run), weights(cand)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((run / "config.json").read_text())["train"]["seed"] == kept
    assert (run / "log.jsonl").read_text() == (cand / "log.jsonl").read_text()
    assert (run / "checkpoints" / "last").is_symlink()
    # candidate 0 is the plain seed-0 run
    single = train_progress(labeled, tmp_path / "single", TINY, TINY_TRAIN)
    c, d = weights(run / "restarts" / "seed0"), weights(tmp_path / "single")
    assert all(torch.equal(c[k], d[k]) for k in c) and single.val_episodes == res.val_episodes
    # each score is the candidate's training objective on the first 3 windows of seed 0's stream
    _, _, stream0, text = training_inputs(run / "restarts" / "seed0", labeled)
    for seed, score in scores.items():
        model, _, _, _ = training_inputs(run / "restarts" / f"seed{seed}", labeled)
        again = restart_score(model, model.encoder.cfg, stream0, text, 3, torch.device("cpu"))
        assert again == pytest.approx(score, rel=1e-6), seed


def test_restarts_resume_inside_the_second_candidate(labeled: Path, tmp_path: Path) -> None:
    cfg = dataclasses.replace(TINY_TRAIN, restarts=2, restart_score_windows=3)
    full = train_progress(labeled, tmp_path / "full", TINY, cfg)
    part = train_progress(labeled, tmp_path / "part", TINY, cfg, stop_after=cfg.steps + 3)
    assert part.steps == cfg.steps + 3 and part.kept_seed is None and not (tmp_path / "part" / "restarts.json").exists()
    assert (tmp_path / "part" / "restarts" / "seed1" / "checkpoints" / "000003").is_dir()
    with pytest.raises(FileExistsError, match="not empty; pass --resume"):
        train_progress(labeled, tmp_path / "part", TINY, cfg)
    resumed = train_progress(labeled, tmp_path / "part", TINY, cfg, resume=True)
    assert resumed.kept_seed == full.kept_seed
    a, b = weights(tmp_path / "full"), weights(tmp_path / "part")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    scores = [json.loads((tmp_path / r / "restarts.json").read_text())["candidates"] for r in ("full", "part")]
    for x, y in zip(*scores, strict=True):
        assert x["seed"] == y["seed"] and x["score"] == pytest.approx(y["score"], rel=1e-5)


def training_inputs(
    run: Path, dataset: Path, checkpoint: Path | None = None
) -> tuple[ProgressModel, TrainConfig, WindowStream, TaskText]:
    """A run's model (at ``checkpoint``, default the last), its TrainConfig, training windows and task text."""
    from prowam_data.tomlconfig import dataclass_from
    from prowam_model.episodes import load_episodes
    from prowam_model.progress.model import load_progress_run, task_text
    from prowam_model.progress.train import training_stream
    from prowam_model.text import text_encoder_for

    config, model, _ = load_progress_run(run, checkpoint)
    episodes = [
        e
        for e in load_episodes(dataset, None, tuple(model.encoder.cfg.image_size))
        if e.episode_index in config["train_episodes"]
    ]
    train_cfg = dataclass_from(TrainConfig, config["train"], "train", run / "config.json", ValueError)
    return (
        model,
        train_cfg,
        training_stream(episodes, train_cfg),
        task_text(text_encoder_for(config), episodes, dataset),
    )


def test_memory_warmup_resets_the_state_of_each_window(labeled: Path, tmp_path: Path) -> None:
    """The first memory_warmup_steps steps start every window from Z_{-1}; later ones carry the state.

    Checkpoint k holds the weights step k + 1 used and the state that step k carried out; each
    logged loss is recomputed from it with a fresh and with the carried state.
    """
    from prowam_model.checkpoint import load_weights
    from prowam_model.progress.model import state_from_tensors
    from prowam_model.progress.train import window_losses

    cfg = dataclasses.replace(TINY_TRAIN, checkpoint_every=1, memory_warmup_steps=3)
    run = tmp_path / "run"
    train_progress(labeled, run, TINY, cfg)
    logged = [json.loads(line)["total"] for line in (run / "log.jsonl").read_text().splitlines()]
    model, _, stream, text = training_inputs(run, labeled)
    fresh_matches, carried_matches = [], []
    for k in range(1, cfg.steps):
        ckpt = run / "checkpoints" / f"{k:06d}"
        load_weights(model, ckpt)
        fresh = model.encoder.initial_state(cfg.batch_size)
        carried = state_from_tensors(fresh, load_file(ckpt / "training_state" / "extra.safetensors"))
        with torch.no_grad():
            losses = [
                float(window_losses(model, model.encoder.cfg, stream.at(k), text, s, torch.device("cpu"))[0]["total"])
                for s in (fresh, carried)
            ]
        fresh_matches.append(abs(losses[0] - logged[k]) < 1e-5)
        carried_matches.append(abs(losses[1] - logged[k]) < 1e-5)
    assert fresh_matches[:2] == [True, True] and carried_matches[:2] == [False, False], (fresh_matches, carried_matches)
    assert carried_matches[2:] == [True, True, True] and not all(fresh_matches[2:]), (fresh_matches, carried_matches)


def loss_on_training_windows(run: Path, dataset: Path, checkpoint: str) -> float:
    """Mean total loss of a checkpoint over the run's own training windows (all steps, state carried)."""
    from prowam_model.progress.train import window_losses, window_start_state

    model, train_cfg, stream, text = training_inputs(run, dataset, run / "checkpoints" / checkpoint)
    cfg = model.encoder.cfg
    state = model.encoder.initial_state(train_cfg.batch_size)
    totals = []
    with torch.no_grad():
        for step in range(train_cfg.steps):
            state = window_start_state(model.encoder, state, step, train_cfg)
            parts, state = window_losses(model, cfg, stream.at(step), text, state, torch.device("cpu"))
            totals.append(float(parts["total"]))
    return sum(totals) / len(totals)


def test_cli_train_loss_falls_and_eval(labeled: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(CONFIG_TOML)
    run = tmp_path / "run"
    assert main(["train", str(labeled), "--stage", "progress", "--out", str(run), "--config", str(cfg)]) == 0
    assert "trained" in capsys.readouterr().out
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 30
    # the same windows before and after: the logged per-step losses are of different windows (episode
    # starts first, which are easy), so comparing the first and last logged steps would mix data and fit
    first, last = (loss_on_training_windows(run, labeled, c) for c in ("000001", "000030"))
    assert last < 0.8 * first, (first, last)
    assert main(["eval", str(run), str(labeled), "--stage", "progress"]) == 0
    metrics = json.loads((run / "eval_progress" / "metrics.json").read_text())
    assert metrics["episodes"] == json.loads((run / "split.json").read_text())["val"]
    for m in metrics["per_episode"].values():
        assert -1.0 <= m["spearman"] <= 1.0 and 0.0 <= m["backward_fraction"] <= 1.0
        assert m["sensitivity_observation"] > 0.0 and m["sensitivity_action"] > 0.0  # the full model reads both
    assert (run / "eval_progress" / "progress_curves.png").exists()
    assert (run / "eval_progress" / "progress_similarity.png").exists()
    saved = json.loads((run / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert SSDTPEConfig.from_dict(saved["model"]).hidden == 16


@pytest.mark.parametrize(
    ("toml", "match"),
    [
        ("[train]\nstepz = 3\n", "unknown key stepz in \\[train\\]"),
        ("[model]\nhidden = 30\nheads = 4\n", "divisible by heads"),
        ('[model]\npreset = "huge"\n', "preset = 'huge'"),
        ("[train]\nsteps = 0\n", "steps = 0 must be >= 1"),
        ("[model]\naggregator = 'gru'\n", "aggregator"),
        ("[train]\nval_episodes = [1, 1]\n", "val_episodes = \\[1, 1\\] lists an episode twice"),
        ("[train]\nval_episodes = [42]\n", "val_episodes \\[42\\] not in the dataset"),
        ("[train]\nval_episodes = 3\n", "val_episodes"),
        (
            "[train]\nspeed_range = [2.0, 1.0]\n",
            "speed_range = \\[2.0, 1.0\\]: need 0 < low \\(2.0\\) <= high \\(1.0\\)",
        ),
        ("[train]\nspeed_range = [0.5]\n", "speed_range"),
        ("[train]\nspeed_segment_steps = -2\n", "speed_segment_steps = -2 must be >= 0"),
        (
            "[train]\nsteps = 5\nmemory_warmup_steps = 6\n",
            "memory_warmup_steps = 6 must be in \\[0, steps = 5\\]",
        ),
        ("[train]\naction_noise_std = -0.5\n", "action_noise_std = -0.5 must be >= 0"),
        ("[train]\nrestarts = 0\n", "restarts = 0 must be >= 1"),
        ("[train]\naction_offset_std = nan\n", "action_offset_std = nan must be >= 0"),
    ],
)
def test_bad_config_one_line(
    labeled: Path, tmp_path: Path, toml: str, match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    rc = main(["train", str(labeled), "--stage", "progress", "--out", str(tmp_path / "r"), "--config", str(cfg)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert re.search(match, err), err
    assert not (tmp_path / "r").exists()


def test_explicit_held_out_episodes(labeled: Path, tmp_path: Path) -> None:
    """``val_episodes`` (cross-validation folds) overrides the seeded split, in config.json and split.json."""
    n_episodes = len(json.loads((labeled / "meta" / "prowam.json").read_text())["ingest"]["episodes"])
    cfg = dataclasses.replace(TINY_TRAIN, steps=1, checkpoint_every=1, val_episodes=(3, 0))
    res = train_progress(labeled, tmp_path / "run", TINY, cfg)
    assert res.val_episodes == [0, 3] and res.train_episodes == [i for i in range(n_episodes) if i not in (0, 3)]
    assert json.loads((tmp_path / "run" / "split.json").read_text())["val"] == [0, 3]
    with pytest.raises(ValueError, match="leave no episode to train on"):
        train_progress(labeled, tmp_path / "all", TINY, dataclasses.replace(cfg, val_episodes=tuple(range(n_episodes))))


def test_dataset_without_prefix_targets(
    sample_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["train", str(sample_dataset), "--stage", "progress", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert "no prowam.prefix_target" in err and "label-prefix" in err


def test_every_variant_trains_a_step(labeled: Path, tmp_path: Path) -> None:
    variants = [
        ({"aggregator": "lstm"}, {}),
        ({"aggregator": "transformer"}, {}),
        ({"aggregator": "none"}, {}),
        ({"inputs": "time_only"}, {}),
        ({"use_temp": False, "use_ord": False}, {}),
        ({}, {"text_encoder": "learned"}),
    ]  # the built-in text fallback: learned word embeddings
    for i, (model_change, train_change) in enumerate(variants):
        res = train_progress(
            labeled,
            tmp_path / f"v{i}",
            dataclasses.replace(TINY, **model_change),
            dataclasses.replace(TINY_TRAIN, steps=2, checkpoint_every=2, **train_change),
        )
        assert res.steps == 2 and all(torch.isfinite(torch.tensor(r["total"])) for r in res.losses)
    # the learned-text run evaluates with its saved vocabulary
    assert main(["eval", str(tmp_path / "v5"), str(labeled), "--stage", "progress"]) == 0
    # the time-only variant never reads observations or actions: the evidence checks are exactly 0
    assert main(["eval", str(tmp_path / "v3"), str(labeled), "--stage", "progress"]) == 0
    overall = json.loads((tmp_path / "v3" / "eval_progress" / "metrics.json").read_text())["overall"]
    assert overall["sensitivity_observation"] == 0.0 and overall["sensitivity_action"] == 0.0


def test_committed_configs_load() -> None:
    from prowam_model.progress.train import load_config

    repo = Path(__file__).resolve().parents[3]
    cpu_model, cpu_train = load_config(repo / "configs" / "progress_cpu.toml")
    default_model, default_train = load_config(None)
    assert cpu_model == default_model and cpu_train == default_train  # the file documents the default
    paper_model, paper_train = load_config(repo / "configs" / "progress_paper.toml")
    assert (paper_model.hidden, paper_model.heads, paper_model.progress_tokens) == (256, 8, 8)
    assert (paper_model.mamba_state, paper_model.mamba_conv, paper_model.mamba_expand) == (16, 4, 2)
    assert (paper_model.tau_p, paper_model.lambda_ord, paper_train.lr) == (0.1, 0.2, 1e-4)
    # the multi-step tasks' stage 1 is the CPU default with three times the steps (episodes three times as long)
    multi_model, multi_train = load_config(repo / "configs" / "progress_multi_step.toml")
    assert multi_model == default_model and multi_train.steps == 3 * default_train.steps
    assert dataclasses.replace(multi_train, steps=default_train.steps) == default_train


def test_all_objectives_off_keeps_the_random_initialisation(labeled: Path, tmp_path: Path) -> None:
    """The paper's "no objective" row: nothing trains the encoder, so every checkpoint holds the seeded
    initialisation; with an objective on the same seed moves the weights."""
    off = dataclasses.replace(TINY, use_sem=False, use_ord=False, use_temp=False)
    assert not off.trains and TINY.trains
    train_progress(labeled, tmp_path / "off", off, TINY_TRAIN)
    train_progress(labeled, tmp_path / "on", TINY, TINY_TRAIN)
    ckpts = tmp_path / "off" / "checkpoints"
    first = load_file(ckpts / "000003" / "pretrained_model" / "model.safetensors")
    last = load_file(ckpts / "000006" / "pretrained_model" / "model.safetensors")
    trained = load_file(tmp_path / "on" / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    assert all(torch.equal(first[k], last[k]) for k in first)
    assert any(not torch.equal(last[k], trained[k]) for k in last)
    rows = [json.loads(line) for line in (tmp_path / "off" / "log.jsonl").read_text().splitlines()]
    assert all(r["total"] == 0.0 and r["grad_norm"] == 0.0 for r in rows)
