"""Synchronised episodes -> LeRobot v3.0 datasets (the only layer that knows LeRobot)."""

from prowam_data.export.episode import Episode, EpisodeError, iter_frames, read_episode
from prowam_data.export.ingest import IngestError, IngestOptions, IngestReport, ingest, ingest_one

__all__ = [
    "Episode",
    "EpisodeError",
    "IngestError",
    "IngestOptions",
    "IngestReport",
    "ingest",
    "ingest_one",
    "iter_frames",
    "read_episode",
]
