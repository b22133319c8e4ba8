"""Topic-mapping files: TOML -> validated :class:`Mapping`, and ``--scaffold``."""

from prowam_data.mapping.config import (
    EpisodeSplit,
    FeatureMap,
    FieldSelector,
    Hdf5Spec,
    Mapping,
    MappingError,
    RobotSpec,
    TaskSource,
    VideoSpec,
    load_mapping,
    parse_mapping,
)

__all__ = [
    "EpisodeSplit",
    "FeatureMap",
    "FieldSelector",
    "Hdf5Spec",
    "Mapping",
    "MappingError",
    "RobotSpec",
    "TaskSource",
    "VideoSpec",
    "load_mapping",
    "parse_mapping",
]
