"""Exact comparison of two LeRobot datasets (imported by tests as ``dataset_compare``).

Two datasets are the same when every parquet table (frames, episodes, tasks) holds
equal columns, info.json and stats.json say the same, and every video is either the
same bytes or decodes to the same pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq


def _files(root: Path, pattern: str) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.glob(pattern) if p.is_file())


def decoded_frames(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def assert_same_dataset(a: Path, b: Path, ignore_columns: tuple[str, ...] = ()) -> None:
    """Every parquet column, info/stats and every video frame of ``a`` and ``b`` are equal."""
    tables_a, tables_b = _files(a, "**/*.parquet"), _files(b, "**/*.parquet")
    assert tables_a == tables_b and tables_a
    for rel in tables_a:
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        assert ta.column_names == tb.column_names, rel
        for col in ta.column_names:
            if col in ignore_columns:
                continue
            assert ta.column(col).equals(tb.column(col)), f"{rel}: column {col} differs"
    for meta in ("info.json", "stats.json"):
        assert json.loads((a / "meta" / meta).read_text()) == json.loads((b / "meta" / meta).read_text()), meta
    videos_a, videos_b = _files(a, "videos/**/*.mp4"), _files(b, "videos/**/*.mp4")
    assert videos_a == videos_b
    for rel in videos_a:
        if (a / rel).read_bytes() == (b / rel).read_bytes():
            continue
        fa, fb = decoded_frames(a / rel), decoded_frames(b / rel)
        assert len(fa) == len(fb), rel
        for k, (x, y) in enumerate(zip(fa, fb, strict=True)):
            np.testing.assert_array_equal(x, y, err_msg=f"{rel} frame {k}")


def episodes_of(root: Path) -> list[dict[str, object]]:
    """prowam's per-episode record (episode index, frames, task) of an ingested dataset."""
    meta = json.loads((root / "meta" / "prowam.json").read_text())
    return [{k: e[k] for k in ("episode_index", "frames", "task")} for e in meta["ingest"]["episodes"]]
