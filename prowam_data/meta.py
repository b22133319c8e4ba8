"""prowam's own metadata inside a LeRobot dataset (``meta/prowam.json``) and atomic JSON."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from prowam_data.constants import DEFAULT_REPO_PREFIX, PROWAM_META_FILE


class MetaError(ValueError):
    """Unreadable prowam metadata."""


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to a temporary file next to ``path``, then rename it into place."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def repo_id_of(dataset: Path) -> str:
    """The repo id prowam recorded for a dataset, else ``local/<folder name>``."""
    return read_prowam_meta(dataset).get("repo_id") or f"{DEFAULT_REPO_PREFIX}/{Path(dataset).name}"


def read_prowam_meta(dataset: Path) -> dict[str, Any]:
    """prowam's metadata of a dataset, or {} for a dataset prowam did not write."""
    path = Path(dataset) / PROWAM_META_FILE
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise MetaError(f"{path}: unreadable prowam metadata ({err})") from err
