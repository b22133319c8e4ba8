"""Writing label features into a LeRobot dataset, and prowam's record of them in ``meta/prowam.json``.

Labels are written with LeRobot's own ``dataset_tools.modify_features`` into a temporary
directory next to the dataset, which then replaces it in one step (``fsutil.replace_dir``): an
interrupted run leaves the old dataset intact. Running again replaces the labels of the same
names; every other column and every video file is carried over unchanged.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.constants import PROWAM_META_FILE
from prowam_data.dataset.meta import DatasetMeta
from prowam_data.dataset.reader import open_lerobot
from prowam_data.fsutil import replace_dir, write_json_atomic

logger = logging.getLogger(__name__)


def write_features(
    meta: DatasetMeta,
    features: dict[str, tuple[np.ndarray, dict[str, Any]]],
    meta_key: str,
    provenance: dict[str, Any],
) -> None:
    """Add (or replace) ``features`` (values in global index order) and record provenance.

    ``provenance`` is stored under ``meta_key`` in ``meta/prowam.json``.
    """
    from lerobot.datasets.dataset_tools import modify_features  # lazy: LeRobot's datasets import in seconds

    root = meta.root
    work = root.parent / f".{root.name}.prowam-labels"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        ds = open_lerobot(meta)
        old = [k for k in features if k in ds.meta.features]
        if old:  # LeRobot adds only new names: drop the old labels first
            stripped = work / "stripped"
            ds = modify_features(ds, remove_features=old, output_dir=stripped, repo_id=ds.repo_id)
        labeled = work / "labeled"
        modify_features(ds, add_features=features, output_dir=labeled, repo_id=ds.repo_id)
        record = dict(meta.prowam)
        record.setdefault("repo_id", ds.repo_id)
        record[meta_key] = provenance
        write_json_atomic(labeled / PROWAM_META_FILE, record)
        for extra in sorted((root / "meta").glob("prowam*")):  # e.g. label plots kept in meta/
            if extra.name != Path(PROWAM_META_FILE).name and not (labeled / "meta" / extra.name).exists():
                (shutil.copytree if extra.is_dir() else shutil.copy2)(extra, labeled / "meta" / extra.name)
        replace_dir(labeled, root, work / "previous")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    logger.info("wrote %s to %s", ", ".join(features), root)


def feature_info(dim: int, names: list[str] | None = None) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [dim], "names": names}
