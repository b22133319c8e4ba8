"""Topic-mapping files: TOML -> validated :class:`Mapping`, and ``--scaffold``."""

from prowam_data.mapping.config import (
    FeatureMap,
    FieldSelector,
    Mapping,
    MappingError,
    RobotSpec,
    TaskSource,
    VideoSpec,
    load_mapping,
    parse_mapping,
)

__all__ = [
    "FeatureMap",
    "FieldSelector",
    "Mapping",
    "MappingError",
    "RobotSpec",
    "TaskSource",
    "VideoSpec",
    "load_mapping",
    "parse_mapping",
]
