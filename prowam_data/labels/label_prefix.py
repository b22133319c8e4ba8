"""``prowam label-prefix``: write progress time and prefix soft targets into a dataset."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data import __version__
from prowam_data.constants import PREFIX_MASK, PREFIX_TARGET, PROGRESS_TIME
from prowam_data.fsutil import exclusive_lock
from prowam_data.labels.dataset_io import feature_info, read_table, write_features
from prowam_data.labels.prefix import PrefixConfig, prefix_targets, progress_time

META_KEY = "label_prefix"


@dataclass
class PrefixReport:
    episodes: int
    frames: int
    width: int  # the dataset's largest M
    tokens: dict[str, list[str]]  # task -> its tokens


def label_prefix(
    root: Path,
    tokenize: Callable[[str], list[str]],
    tokenizer_info: dict[str, Any],
    cfg: PrefixConfig | None = None,
) -> PrefixReport:
    """Compute r_t, y_{t,j} and the prefix mask for every frame and write them into ``root``."""
    root = Path(root)
    cfg = cfg or PrefixConfig()
    with exclusive_lock(root):
        table = read_table(root, [])
        tokens = {task: tokenize(task) for task in sorted(set(table.tasks.values()))}
        empty = [t for t, tok in tokens.items() if not tok]
        if empty:
            raise ValueError(f"{root}: task {empty[0]!r} has no tokens")
        width = max(len(t) for t in tokens.values())
        n = len(table.episode_index)
        r = np.zeros((n, 1), dtype=np.float32)
        y = np.zeros((n, width), dtype=np.float32)
        mask = np.zeros((n, width), dtype=np.float32)
        for ep, start, stop in table.bounds:
            m = len(tokens[table.tasks[ep]])
            r[start:stop, 0] = progress_time(stop - start)
            y[start:stop], mask[start:stop] = prefix_targets(stop - start, m, cfg.sigma, width)
        positions = [f"j{j}" for j in range(1, width + 1)]
        provenance = {
            "prowam_version": __version__,
            "tokenizer": tokenizer_info,
            "params": dataclasses.asdict(cfg),
            "width": width,
            "tasks": {task: {"tokens": tok, "num_tokens": len(tok)} for task, tok in tokens.items()},
        }
        write_features(
            root,
            {
                PROGRESS_TIME: (r, feature_info(1, ["r_t"])),
                PREFIX_TARGET: (y, feature_info(width, positions)),
                PREFIX_MASK: (mask, feature_info(width, positions)),
            },
            META_KEY,
            provenance,
        )
    return PrefixReport(len(table.bounds), n, width, tokens)
