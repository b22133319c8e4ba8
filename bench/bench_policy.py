"""Online policy latency: ms per control tick (SS-DTPE update) and per action chunk (WAM sampling).

Loads a stage-2 run as ``ProWAMPolicy`` and drives it with observations of the sample task's
gymnasium env (``prowam/PickPlace-v0``), timing every ``act`` call; ticks that replan (every
``n_action_steps``) include the Euler sampling of a new chunk. The limit it is compared
against: the control period of the dataset (1/15 s = 66.7 ms at 15 fps) — a tick that
replans must fit in it for synchronous control. A figure printer, not a test.

    .venv/bin/python bench/bench_policy.py runs/sample/wam
    .venv/bin/python bench/bench_policy.py runs/sample/wam --ticks 200 --device cuda
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, nargs="?", default=REPO / "runs" / "sample" / "wam")
    p.add_argument("--ticks", type=int, default=96)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    import gymnasium as gym

    import prowam_env  # noqa: F401
    from prowam_model.wam.policy import ProWAMPolicy

    policy = ProWAMPolicy.from_run(args.run, device=args.device)
    env = gym.make("prowam/PickPlace-v0").unwrapped
    obs, _ = env.reset(seed=0)
    policy.reset()
    policy.act(obs, env.task)  # warm-up (allocations, first text encoding)
    policy.reset()
    tick_ms, chunk_ms = [], []
    for i in range(args.ticks):
        replans = i % policy.n_action_steps == 0
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        chunk = policy.act(obs, env.task)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        ms = 1000 * (time.perf_counter() - t0)
        (chunk_ms if replans else tick_ms).append(ms)
        obs, _, terminated, truncated, _ = env.step(chunk[0])
        if terminated or truncated:
            obs, _ = env.reset(seed=i)
            policy.reset()
    cfg = policy.cfg
    period_ms = 1000 / 15
    print(f"policy {args.run} ({cfg.variant}, H_a {cfg.action_horizon}, {cfg.flow.infer_steps} Euler steps, "
          f"n_action_steps {policy.n_action_steps}) on {args.device}, "
          f"torch threads {torch.get_num_threads()}")  # fmt: skip
    print(f"tick without replanning (SS-DTPE update): median {np.median(tick_ms):7.2f} ms  p90 "
          f"{np.percentile(tick_ms, 90):7.2f} ms  ({len(tick_ms)} ticks)")  # fmt: skip
    print(f"tick with a new action chunk           : median {np.median(chunk_ms):7.2f} ms  p90 "
          f"{np.percentile(chunk_ms, 90):7.2f} ms  ({len(chunk_ms)} chunks)")  # fmt: skip
    amortised = (np.sum(tick_ms) + np.sum(chunk_ms)) / args.ticks
    print(f"amortised per tick {amortised:.2f} ms; control period at 15 fps {period_ms:.1f} ms "
          f"-> replanning tick uses {np.median(chunk_ms) / period_ms:.0%} of it")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
