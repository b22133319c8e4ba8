"""``prowam inspect``: what a log or a dataset holds, as plain data (the CLI prints it)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prowam_data.dataset import is_dataset, read_prowam_meta, repo_id_of
from prowam_data.readers import open_log


class InspectError(ValueError):
    """A path that is neither a log nor a LeRobot dataset."""


def log_summary(path: Path) -> dict[str, Any]:
    with open_log(path) as reader:
        topics = reader.topics()
        meta = reader.metadata()
        fmt = reader.format
    firsts = [t.first_t_ns for t in topics if t.first_t_ns is not None]
    lasts = [t.last_t_ns for t in topics if t.last_t_ns is not None]
    return {
        "path": str(path),
        "format": fmt,
        "messages": sum(t.count for t in topics),
        "start_t_ns": min(firsts) if firsts else None,
        "duration_s": (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0,
        "topics": [
            {
                "name": t.name,
                "type": t.msgtype,
                "count": t.count,
                "rate_hz": round(t.rate_hz, 3),
                "duration_s": round(t.duration_s, 3),
                "supported": t.supported,
            }
            for t in topics
        ],
        "metadata": meta,
    }


def dataset_summary(path: Path) -> dict[str, Any]:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    info = json.loads((path / "meta" / "info.json").read_text())
    prowam = read_prowam_meta(path)
    repo_id = repo_id_of(path)
    meta = LeRobotDatasetMetadata(repo_id, root=path)
    episodes = meta.episodes
    lengths = [int(n) for n in episodes["length"]] if episodes is not None else []
    features = {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in info["features"].items()}
    return {
        "path": str(path),
        "repo_id": repo_id,
        "codebase_version": info.get("codebase_version"),
        "fps": info["fps"],
        "robot_type": info.get("robot_type"),
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "episode_lengths": lengths,
        "tasks": list(meta.tasks.index) if meta.tasks is not None else [],
        "features": features,
        "prowam_labels": sorted(k for k in features if k.startswith("prowam.")),
        "prowam_metadata": sorted(k for k in prowam if k not in ("version", "prowam_version", "repo_id")),
    }


def summarize(path: Path) -> dict[str, Any]:
    """A log summary or a dataset summary, by what ``path`` is."""
    path = Path(path)
    if not path.exists():
        raise InspectError(f"{path}: no such file or directory")
    if path.is_dir() and is_dataset(path):
        return {"kind": "dataset", **dataset_summary(path)}
    return {"kind": "log", **log_summary(path)}
