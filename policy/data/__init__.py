"""The AdapTac dataset: episodes -> camera-frame training samples at 5 Hz, through a disk cache.

- ``cloud``: depth -> points -> workspace crop -> 5 mm voxels (mean xyz and colour per voxel)
- ``tactile_features``: 3DTacDex canonical (120, 12) taxel features and the fixed taxel graph
- ``forces``: net force on the hand (every taxel rotated into the camera frame, summed)
- ``normalize``: the action normaliser (to [-1, 1]) and its inverse
- ``augment``: SE(3) augmentation applied consistently to cloud, TCP, pad poses and forces
- ``poses``: 25-D action <-> TCP poses, camera <-> base frame
- ``cache``: the per-episode memory-mapped cache file and its keys
- ``extract``: one episode -> the cache arrays
- ``dataset``: ``PolicyDataset`` (sample layout in its docstring)
- ``collate``: samples -> one batch (clouds concatenated with a batch column, the rest stacked)
- ``shared_batches``: worker -> training process through recycled shared-memory slots (no per-batch copy)
- ``allocator``: DataLoader workers keep their freed heap (glibc thresholds), so samples do not page-fault
"""

from policy.data.collate import collate
from policy.data.dataset import BuildReport, DatasetError, EpisodeEntry, PolicyDataset, resolve_episodes
from policy.data.extract import EpisodeDataError
from policy.data.normalize import ActionNormalizer

__all__ = [
    "ActionNormalizer",
    "BuildReport",
    "DatasetError",
    "EpisodeDataError",
    "EpisodeEntry",
    "PolicyDataset",
    "collate",
    "resolve_episodes",
]
