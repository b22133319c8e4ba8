"""The training-loop skeleton both stages share: schedule, run directory, resume, log and checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from prowam_model.checkpoint import save_checkpoint
from prowam_model.training import cosine_schedule, prepare_run, resume_from, train_loop


def test_cosine_schedule_warms_up_then_decays_to_zero() -> None:
    f = cosine_schedule(warmup_steps=4, steps=14)
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(4) == pytest.approx(1.0) and f(9) == pytest.approx(0.5) and f(14) == pytest.approx(0.0)
    assert f(100) == pytest.approx(0.0)  # past the end it stays at 0
    g = cosine_schedule(warmup_steps=0, steps=10)
    assert g(0) == 1.0 and all(g(s) >= g(s + 1) for s in range(12))


def _toy() -> tuple[torch.nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    return model, opt, torch.optim.lr_scheduler.LambdaLR(opt, cosine_schedule(0, 10))


def _run(run: Path, start: int, end: int, saved: list[int], model, opt, sched) -> list[dict[str, float]]:
    x = torch.arange(12.0).reshape(4, 3)

    def step_fn(step: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        loss = (model(x) - 1.0).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        return {"total": loss, "half": loss / 2}, norm

    def save_fn(steps_done: int) -> None:
        saved.append(steps_done)
        save_checkpoint(run, steps_done, model, {"stage": "toy"}, opt, {}, {"lr": sched.get_last_lr()[0]})

    losses, loop_s = train_loop(
        run=run, start=start, end=end, total=10, step_fn=step_fn, save_fn=save_fn, sched=sched, log_every=3,
        checkpoint_every=4, desc="toy", postfix={"loss": "total"}, progress=False,
    )  # fmt: skip
    assert loop_s >= 0.0
    return losses


def test_train_loop_logs_checkpoints_and_resumes_exactly(tmp_path: Path) -> None:
    full, part = tmp_path / "full", tmp_path / "part"
    for run in (full, part):
        assert prepare_run(run, resume=False, config={"stage": "toy"}) is None
        assert json.loads((run / "config.json").read_text()) == {"stage": "toy"}
    saved: list[int] = []
    model, opt, sched = _toy()
    rows = _run(full, 0, 10, saved, model, opt, sched)
    assert [r["step"] for r in rows] == [1, 3, 6, 9]  # the first step, then every log_every
    assert saved == [4, 8, 10]  # every checkpoint_every, and the last step
    assert [json.loads(line) for line in (full / "log.jsonl").read_text().splitlines()] == rows
    assert rows[0]["half"] == pytest.approx(rows[0]["total"] / 2) and rows[-1]["total"] < rows[0]["total"]

    saved_part: list[int] = []
    m2, o2, s2 = _toy()
    _run(part, 0, 5, saved_part, m2, o2, s2)  # stopped after step 5; last checkpoint at 4
    ckpt = prepare_run(part, resume=True, config={"stage": "toy"})
    assert ckpt is not None and ckpt.name == "000004"
    m3, o3, s3 = _toy()
    start, extra = resume_from(ckpt, m3, o3, s3)
    assert start == 4 and extra == {} and s3.last_epoch == 4
    _run(part, start, 10, saved_part, m3, o3, s3)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(m3.state_dict()[k], v)


def test_prepare_run_refuses_a_non_empty_run_without_resume(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileExistsError):
        prepare_run(tmp_path, resume=False, config={})
