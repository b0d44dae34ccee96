"""Datasets: the HDF5 store, simulated PyBullet scenes, and importers for ROS bags and videos.

``perceptcore.data.open(path, split=...)`` gives a torch ``Dataset``; the simulator and the
importers (imported on use, as they pull in PyBullet, rosbags and OpenCV) write stores.
"""

from .splits import DEFAULT_SPLITS, SPLIT_NAMES, assign_splits, parse_splits
from .store import SCHEMA_VERSION, PerceptDataset, StoreWriter, info, open

__all__ = [
    "DEFAULT_SPLITS",
    "SCHEMA_VERSION",
    "SPLIT_NAMES",
    "PerceptDataset",
    "StoreWriter",
    "assign_splits",
    "info",
    "open",
    "parse_splits",
]
