"""Closed-loop evaluation of a stage-2 run in a gymnasium environment (``prowam eval RUN --env NAME``).

The environment is plain gymnasium: ``NAME`` is any registered id, or ``module:id`` to import
the module that registers it first (gymnasium's own syntax), e.g. ``prowam/PickPlace-v0``
(the sample task, registered by ``prowam_env``). Its observations must carry the run's camera
key and ``observation.state``; ``env.unwrapped.task`` (or ``info["task"]``) is the instruction.
Reports the success rate and the cumulative stage completion S_k over the episodes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prowam_model.wam.policy import ProWAMPolicy


class EnvSetupError(ValueError):
    """An environment that cannot be made (unknown id, missing module); the message names it."""


def make_env(name: str, kwargs: dict[str, Any] | None = None) -> Any:
    """``gym.make(name, **kwargs)``; ``kwargs`` are the env's constructor arguments (``--env-kwargs``)."""
    import gymnasium as gym

    import prowam_env  # noqa: F401 (registers prowam/PickPlace-v0)

    try:
        return gym.make(name, **(kwargs or {}))
    except (gym.error.Error, ModuleNotFoundError, ImportError) as err:
        raise EnvSetupError(f"--env {name}: cannot make this gymnasium environment ({err})") from err
    except TypeError as err:  # an argument the env's constructor does not take
        raise EnvSetupError(f"--env {name} --env-kwargs {kwargs}: {err}") from err


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    """``--env-kwargs``: a JSON object of the env's constructor arguments, e.g. '{"image_size": 128}'."""
    if not text:
        return {}
    try:
        kwargs = json.loads(text)
    except json.JSONDecodeError as err:
        raise EnvSetupError(f"--env-kwargs {text!r}: not JSON ({err.msg} at character {err.pos})") from err
    if not isinstance(kwargs, dict):
        raise EnvSetupError(f"--env-kwargs {text!r}: must be a JSON object of the env's arguments")
    return kwargs


def evaluate_closed_loop(
    run: Path,
    env_name: str,
    episodes: int,
    seed: int = 0,
    out: Path | None = None,
    video: Path | None = None,
    n_action_steps: int | None = None,
    checkpoint: Path | None = None,
    progress: bool = False,
    euler_steps: int | None = None,
    async_lead: int = 0,
    anchor_latch: bool = True,
    async_inpaint: bool = False,
    gripper_min_hold: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    start_hold: bool = False,
) -> dict[str, Any]:
    """Roll the policy of ``run`` out for ``episodes`` episodes (seeds seed, seed + 1, ...); writes closed_loop.json."""
    from prowam_env.rollout import rollout

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1 for a closed-loop eval, got {episodes}")
    if start_hold and not async_lead:
        raise ValueError("--start-hold needs --async-lead L > 0 (the first chunk is sampled in the background)")
    policy = ProWAMPolicy.from_run(
        run, checkpoint, n_action_steps=n_action_steps, seed=seed, euler_steps=euler_steps, async_lead=async_lead,
        anchor_latch=anchor_latch, async_inpaint=async_inpaint, gripper_min_hold=gripper_min_hold,
    )  # fmt: skip
    env = make_env(env_name, env_kwargs)
    try:
        result = rollout(env.unwrapped, policy, episodes, seed, video_path=video, progress=progress,
                         start_hold=start_hold)  # fmt: skip
    finally:
        env.close()
        policy.close()
    metrics = {
        "run": str(Path(run).resolve()),
        "env": env_name,
        "env_kwargs": env_kwargs or {},
        "seed": seed,
        "n_action_steps": policy.n_action_steps,
        "euler_steps": euler_steps,
        "async_lead": async_lead,
        "async_inpaint": async_inpaint,
        "start_hold": start_hold,
        "gripper_min_hold": gripper_min_hold,
        "anchor_latch": anchor_latch if policy.cfg.anchors else None,
        "variant": policy.cfg.variant,
        **result.to_dict(),
    }
    out = Path(out) if out else Path(run) / "eval_closed_loop"
    out.mkdir(parents=True, exist_ok=True)
    (out / "closed_loop.json").write_text(json.dumps(metrics, indent=2) + "\n")
    metrics["out"] = str(out)
    return metrics
