"""Open a stage-2 run, whichever tool trained it: ``prowam train --stage wam`` or
``lerobot-train --policy.type=prowam`` (its output folder, a checkpoint, or ``pretrained_model``).

The second goes through the LeRobot policy plugin (``plugins/lerobot_policy_prowam``, installed
beside prowam by ``scripts/setup.sh``), which imports the model modules, never this one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prowam_model.checkpoint import CheckpointError, lerobot_prowam_folder
from prowam_model.wam.model import ProWAM, load_wam_checkpoint


def load_wam_run(run: Path, checkpoint: Path | None = None) -> tuple[dict[str, Any], ProWAM, Path]:
    """A stage-2 run's config, model (eval mode) and checkpoint path."""
    run = Path(run)
    folder = lerobot_prowam_folder(Path(checkpoint) if checkpoint else run)
    if folder is None:
        return load_wam_checkpoint(run, checkpoint)
    try:  # lazy: the plugin imports LeRobot's policy modules (seconds), needed only for its checkpoints
        from lerobot_policy_prowam.convert import load_lerobot_prowam
    except ImportError as err:
        raise CheckpointError(f"{folder}: a lerobot-train checkpoint; install plugins/lerobot_policy_prowam") from err
    return load_lerobot_prowam(folder)
