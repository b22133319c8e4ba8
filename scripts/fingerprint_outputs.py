"""Fingerprint every output of the pipeline on the sample, to show that a refactor changed none.

Runs, through the ``prowam`` CLI of this checkout, ingest of ``sample_data/mcap``, ``label-gates``,
``label-prefix``, a 20-step stage-1 training and a 20-step stage-2 training (autoencoder fitted for
20 steps) at fixed seeds, then writes a JSON of SHA-256 digests:

- every parquet file and every video file of the dataset (bytes);
- ``meta/*.json`` with the fields that record times or absolute paths removed;
- every tensor of both runs' last checkpoints (``model.safetensors``) and the autoencoder.

Usage:
    .venv/bin/python scripts/fingerprint_outputs.py --work /tmp/fp_before --out /tmp/before.json
    # ... change the code ...
    .venv/bin/python scripts/fingerprint_outputs.py --work /tmp/fp_after --out /tmp/after.json
    .venv/bin/python scripts/fingerprint_outputs.py --compare /tmp/before.json /tmp/after.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# keys whose values are wall-clock times, durations or absolute paths
VOLATILE = ("time", "date", "created", "duration", "elapsed", "seconds", "path", "root", "host", "_s")


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _volatile(key: str) -> bool:
    k = key.lower()
    return any(v in k for v in VOLATILE)


def _scrub(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _scrub(v) for k, v in value.items() if not _volatile(k)}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        return "<abs path>"
    return value


def _tensors(path: Path) -> dict[str, str]:
    from safetensors.numpy import load_file

    return {name: _sha(arr.tobytes()) + f" {arr.dtype} {list(arr.shape)}" for name, arr in load_file(path).items()}


def fingerprint_dataset(root: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(root))
        if p.suffix in (".parquet", ".mp4"):
            out[rel] = _sha(p.read_bytes())
        elif p.suffix == ".json" and rel.startswith("meta/"):
            out[rel] = _sha(json.dumps(_scrub(json.loads(p.read_text())), sort_keys=True).encode())
    return out


def fingerprint_run(run: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for p in sorted(run.rglob("*.safetensors")):
        rel = str(p.relative_to(run))
        if "optimizer" in rel or "rng" in rel:
            continue
        for name, digest in _tensors(p).items():
            out[f"{rel}:{name}"] = digest
    return out


def _prowam(*args: str | Path) -> None:
    cmd = [str(ROOT / ".venv" / "bin" / "prowam"), *map(str, args)]
    print("$", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def run_all(work: Path) -> dict[str, Any]:
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    ds = work / "dataset"
    _prowam("ingest", "sample_data/mcap", "--mapping", "sample_data/mapping.toml", "--out", ds,
            "--repo-id", "local/fingerprint")  # fmt: skip
    _prowam("label-gates", ds, "--config", "sample_data/labels.toml")
    _prowam("label-prefix", ds)
    dataset = fingerprint_dataset(ds)
    _prowam("train", ds, "--stage", "progress", "--out", work / "progress", "--steps", "20")
    # stage 2 with the default config, 20 steps and a 20-step autoencoder fit
    cfg = tomllib.loads((ROOT / "configs" / "wam_cpu.toml").read_text())
    text = (ROOT / "configs" / "wam_cpu.toml").read_text()
    assert cfg["model"]["autoencoder"]["steps"] != 20
    text = text.replace(f"steps = {cfg['model']['autoencoder']['steps']}\n", "steps = 20\n", 1)
    text = text.replace(f"warmup_steps = {cfg['train']['warmup_steps']}", "warmup_steps = 5", 1)
    (work / "wam.toml").write_text(text)
    _prowam("train", ds, "--stage", "wam", "--progress", work / "progress", "--out", work / "wam",
            "--config", work / "wam.toml", "--steps", "20")  # fmt: skip
    return {"dataset": dataset, "progress": fingerprint_run(work / "progress"), "wam": fingerprint_run(work / "wam")}


def compare(a: dict[str, Any], b: dict[str, Any]) -> int:
    bad = 0
    for part in ("dataset", "progress", "wam"):
        pa, pb = a[part], b[part]
        missing, extra = sorted(set(pa) - set(pb)), sorted(set(pb) - set(pa))
        differ = sorted(k for k in set(pa) & set(pb) if pa[k] != pb[k])
        for k in missing:
            print(f"{part}: {k} only in the first")
        for k in extra:
            print(f"{part}: {k} only in the second")
        for k in differ:
            print(f"{part}: {k} differs")
        bad += len(missing) + len(extra) + len(differ)
        print(f"{part}: {len(pa)} entries, {len(differ)} differ, {len(missing) + len(extra)} unmatched")
    print("identical" if bad == 0 else f"{bad} differences")
    return 0 if bad == 0 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, help="scratch directory (emptied)")
    ap.add_argument("--out", type=Path, help="fingerprint JSON to write")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    args = ap.parse_args()
    if args.compare:
        a, b = (json.loads(p.read_text()) for p in args.compare)
        return compare(a, b)
    if args.work is None or args.out is None:
        ap.error("--work and --out are needed (or --compare A B)")
    fp = run_all(args.work)
    args.out.write_text(json.dumps(fp, indent=1, sort_keys=True))
    print(f"wrote {args.out}: " + ", ".join(f"{k} {len(v)}" for k, v in fp.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
