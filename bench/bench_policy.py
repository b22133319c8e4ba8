"""Online policy latency: ms per control tick, synchronous and asynchronous, with and without the KV cache.

Loads a stage-2 run as ``ProWAMPolicy`` and drives it with observations of the sample task's
gymnasium env (``prowam/PickPlace-v0``), timing every ``act`` call. Settings, each in turn on the
same run and episodes:

- ``uncached``: the context recomputed at every Euler step (the form before the KV cache);
- ``sync``: KV cache, the run's Euler steps, a replanning tick samples the chunk itself;
- ``sync-K``: the same with K Euler steps (``--euler-steps``, default 5 and 3);
- ``async``: KV cache, the next chunk sampled in a background thread ``--async-lead`` ticks early
  (default 1 and 2; ``--async-euler-steps``, default the run's and 5);
- ``async … hold``: the same, and an episode's first chunk is sampled in the background too while
  the robot executes the env's ``hold_action()`` for the lead's ticks (``prowam eval --start-hold``).

Three kinds of tick are reported apart: an episode's first (without ``hold`` it samples the first
chunk itself: there is no earlier observation to start from, and the robot is at rest), the other
ticks that take a new chunk, and the ticks that only pop the queue.

Ticks start every control period, as on a robot (the rest of each period is slept), so the
background sampler gets the time a real control loop gives it.

The limit: the control period of the dataset (1/15 s = 66.7 ms at 15 fps); half of it (33 ms) is
the target for a synchronous replanning tick. A figure printer, not a test; run it on an idle
machine.

    .venv/bin/python bench/bench_policy.py runs/sample/wam
    .venv/bin/python bench/bench_policy.py runs/sample/wam --ticks 200 --device cuda
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

os.environ.setdefault("TQDM_DISABLE", "1")

import gymnasium as gym  # noqa: E402 (after TQDM_DISABLE)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import cpu_model  # noqa: E402

import prowam_env  # noqa: E402, F401 (registers prowam/PickPlace-v0)
from prowam_model.wam.policy import ProWAMPolicy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERIOD_MS = 1000 / 15


class Ticks(NamedTuple):
    """Milliseconds per ``act`` call, by kind of tick."""

    first: list[float]  # an episode's first tick (samples the first chunk)
    chunk: list[float]  # the other ticks that take a new chunk
    other: list[float]  # ticks that pop the queue


def measure(policy: ProWAMPolicy, ticks: int, device: str, real_time: bool, hold: bool = False) -> Ticks:
    """``ticks`` ticks of the env, timed.

    ``real_time``: ticks start every control period, as on a robot (the rest of a period is slept), so
    that a chunk sampled in the background has the time the robot gives it. ``hold``: every episode
    starts with ``policy.reset(hold_action=env.hold_action())``."""
    env = gym.make("prowam/PickPlace-v0").unwrapped
    obs, _ = env.reset(seed=0)

    def reset() -> None:
        policy.reset(hold_action=env.hold_action() if hold else None)

    reset()
    policy.act(obs, env.task)  # warm-up (allocations, first text encoding)
    reset()
    out = Ticks([], [], [])
    next_tick = time.perf_counter()
    for i in range(ticks):
        if real_time:
            time.sleep(max(0.0, next_tick - time.perf_counter()))
            next_tick += PERIOD_MS / 1000
        first = policy._t == 0
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        chunk = policy.act(obs, env.task)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        ms = 1000 * (time.perf_counter() - t0)
        (out.first if first else out.chunk if len(chunk) == policy.n_action_steps else out.other).append(ms)
        obs, _, terminated, truncated, _ = env.step(chunk[0])
        if terminated or truncated:
            obs, _ = env.reset(seed=i)
            reset()
    env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, nargs="?", default=REPO / "runs" / "sample" / "wam")
    p.add_argument("--ticks", type=int, default=96)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--euler-steps", type=int, nargs="*", default=[5, 3], help="fewer Euler steps to time")
    p.add_argument("--async-lead", type=int, nargs="*", default=[1, 2],
                   help="ticks ahead the asynchronous mode starts a chunk (one setting each)")  # fmt: skip
    p.add_argument("--async-euler-steps", type=int, nargs="*", default=[0, 5],
                   help="Euler steps of the asynchronous settings (0: the run's)")  # fmt: skip
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
          f"torch threads {torch.get_num_threads()}")  # fmt: skip
    settings: list[tuple[str, dict[str, Any], bool]] = [("uncached", {"kv_cache": False}, False), ("sync", {}, False)]
    settings += [(f"sync-{k}", {"euler_steps": k}, False) for k in args.euler_steps]
    for lead in args.async_lead:
        for k in args.async_euler_steps:
            steps = {"euler_steps": k} if k else {}
            for hold in (False, True):
                name = f"async-{k or 'run'} (lead {lead}{', hold' if hold else ''})"
                settings += [(name, {"async_lead": lead, **steps}, hold)]
    for name, kwargs, hold in settings:
        policy = ProWAMPolicy.from_run(args.run, device=args.device, **kwargs)
        ticks = measure(policy, args.ticks, args.device, real_time=True, hold=hold)
        policy.close()
        steps = kwargs.get("euler_steps", policy.cfg.flow.infer_steps)
        running = ticks.chunk + ticks.other
        worst = max(running)
        print(
            f"{name:<22} {steps:>2} Euler steps: new-chunk tick median {np.median(ticks.chunk):6.1f} ms "
            f"(p90 {np.percentile(ticks.chunk, 90):6.1f}), other ticks median {np.median(ticks.other):5.1f} ms, "
            f"slowest after an episode's first {worst:6.1f} ms = {worst / PERIOD_MS:.0%} of the "
            f"{PERIOD_MS:.1f} ms period; episode's first tick median {np.median(ticks.first):6.1f} ms "
            f"({len(ticks.first)} episodes)"
        )
    cfg = policy.cfg
    print(f"policy {args.run} ({cfg.variant}, H_a {cfg.action_horizon}, n_action_steps {policy.n_action_steps}) "
          f"on {args.device}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
