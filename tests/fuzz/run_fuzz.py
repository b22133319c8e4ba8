"""The long fuzz run: ``python tests/fuzz/run_fuzz.py --cases 50000 --seed 1``.

Prints cases run, outcomes, failures by exception type, and for the first failure of each
type the case (seed log, mutator, seed) and the command that replays it.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import Outcome, image_cases, plan, run_case  # noqa: E402
from mutators import Case, realdata_seeds, sample_seeds  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=50_000, help="number of mutated inputs (default 50000)")
    ap.add_argument("--seed", type=int, default=1, help="master seed; cases are deterministic in it")
    ap.add_argument("--minutes", type=float, default=0, help="stop after this long (0: no limit)")
    ap.add_argument("--replay", nargs=3, metavar=("SEED_LOG", "MUTATOR", "SEED"), help="run one case and show it")
    ap.add_argument("--index", type=int, default=None, help="with --replay: the case's index")
    ap.add_argument("--keep", type=Path, default=None, help="with --replay: write the mutated log here")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="prowam-fuzz-") as tmp:
        work = Path(tmp)
        (work / "seeds").mkdir()
        seeds = {s.name: s for s in sample_seeds(work / "seeds") + realdata_seeds(work / "seeds")}
        if "torch" in sys.modules:
            print("warning: torch was imported by the readers", file=sys.stderr)
        if args.replay:
            case = Case(args.replay[0], args.replay[1], int(args.replay[2]), args.index)
            out = run_case(case, seeds, args.keep or work, keep=args.keep is not None)
            print(f"{case}\n  mutation: {out.detail}\n  result: {out.result} {out.records or ''}\n{out.message}")
            return 1 if out.failed else 0
        cases = cycle_plan(list(seeds.values()), args.cases, args.seed)
        return run(cases, seeds, work, args.minutes)


def cycle_plan(seeds: list, total: int, seed: int) -> list[Case]:
    """Rounds of (every record boundary, random mutations, bad images) until ``total`` cases."""
    cases: list[Case] = []
    rnd = 0
    while len(cases) < total:
        s = seed + rnd * 7919
        cases += plan(seeds, per_seed=200, seed=s, boundaries_per_seed=None if rnd == 0 else 20)
        cases += image_cases(60, s)
        rnd += 1
    # a fixed shuffle, so that a time-limited run still sees every seed log and mutator
    random.Random(seed).shuffle(cases)
    return cases[:total]


def run(cases: list[Case], seeds: dict, work: Path, minutes: float) -> int:
    start = time.monotonic()
    results: Counter[str] = Counter()
    by_mutator: Counter[tuple[str, str]] = Counter()
    failures: dict[str, Outcome] = {}
    fail_count: Counter[str] = Counter()
    done = 0
    for case in cases:
        if minutes and time.monotonic() - start > minutes * 60:
            break
        out = run_case(case, seeds, work)
        done += 1
        results[out.result if not out.failed else "FAILED"] += 1
        by_mutator[case.mutator, out.result if not out.failed else "FAILED"] += 1
        if out.failed:
            fail_count[out.result] += 1
            failures.setdefault(out.result, out)
        if done % 1000 == 0:
            failed = sum(fail_count.values())
            print(f"... {done} cases, {time.monotonic() - start:.0f} s, failures {failed}", flush=True)
    elapsed = time.monotonic() - start
    print(f"cases run: {done} in {elapsed:.1f} s ({done / max(elapsed, 1e-9):.0f}/s)")
    print(f"outcomes: {dict(results)}")
    for name in sorted({m for m, _ in by_mutator}):
        print(f"  {name}: " + ", ".join(f"{r} {n}" for (m, r), n in sorted(by_mutator.items()) if m == name))
    print(f"failures by exception type: {dict(fail_count) or 'none'}")
    for kind, out in failures.items():
        c = out.case
        idx = "" if c.index is None else f" --index {c.index}"
        print(f"first {kind}: {c}\n  mutation: {out.detail}")
        print(f"  replay: python tests/fuzz/run_fuzz.py --replay {c.seed_log} {c.mutator} {c.seed}{idx}")
        print("  " + out.message.strip().replace("\n", "\n  "))
    return 1 if fail_count else 0


if __name__ == "__main__":
    sys.exit(main())
