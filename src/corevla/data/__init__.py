"""Demonstration datasets in the LeRobot v3.0 format, written and read without `lerobot`.

See `corevla.data.lerobot_v3` for the overview and docs/dataset.md for the layout.
"""

from corevla.data.reader import LoadedDataset, iter_episodes, load_dataset, read_sources
from corevla.data.schema import (
    CODEBASE_VERSION,
    DatasetFormatError,
    image_feature,
    langswitch_features,
    vector_feature,
    video_feature,
)
from corevla.data.validate import validate
from corevla.data.video import VideoEncoding
from corevla.data.writer import DatasetWriter, consolidate, scan_staging

__all__ = [
    "CODEBASE_VERSION",
    "DatasetFormatError",
    "DatasetWriter",
    "LoadedDataset",
    "VideoEncoding",
    "consolidate",
    "image_feature",
    "iter_episodes",
    "langswitch_features",
    "load_dataset",
    "read_sources",
    "scan_staging",
    "validate",
    "vector_feature",
    "video_feature",
]
