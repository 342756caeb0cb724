"""Depth image -> camera-frame points -> workspace crop -> voxels (mean position and colour per voxel).

Voxel coordinates are ``floor(p / voxel_size)`` (equal cells everywhere; RISE's int cast merges the two cells either
side of 0), unique per cloud and sorted in (x, y, z) lexicographic order, which is the order ``policy.sparse``
expects (it then skips a gather per lookup).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
import torch

# Voxel keys pack three shifted coordinates into 15-bit fields (|c| < 2**14 voxels: 82 m at 5 mm) above an 18-bit
# field for the point's index, so one plain (SIMD) sort of int64 keys both groups points by voxel and says where each
# came from: about 10x faster than np.unique(return_inverse=True), which matters for per-sample re-voxelisation.
_KEY_BITS = 15
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_PLACE_VALUES = np.array([2.0 ** (2 * _KEY_BITS), 2.0 ** _KEY_BITS, 1.0])
_INDEX_BITS = 18
_INDEX_MASK = (1 << _INDEX_BITS) - 1


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of an RGB-D camera whose colour and depth images are registered (same size, same pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale_m: float  # metres per depth unit
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = ()

    @classmethod
    def from_calibration(cls, record: dict) -> PinholeCamera:
        """From an episode's ``calibration["camera/<name>"]`` record."""
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale_m") if k not in record]
        if missing:
            raise ValueError(f"camera calibration lacks {missing}")
        return cls(
            int(record["width"]),
            int(record["height"]),
            float(record["fx"]),
            float(record["fy"]),
            float(record["cx"]),
            float(record["cy"]),
            float(record["depth_scale_m"]),
            record.get("distortion_model", "plumb_bob"),
            tuple(float(v) for v in record.get("distortion", ())),
        )

    @cached_property
    def rays(self) -> np.ndarray:
        """(H, W, 2) float32 normalised image coordinates (x/z, y/z) of every pixel centre, undistorted when the
        calibration has distortion (computed once per camera)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        if any(abs(d) > 0 for d in self.distortion):
            k = np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]])
            pixels = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
            rays = cv2.undistortPoints(pixels, k, np.asarray(self.distortion, dtype=np.float64))
            return rays.reshape(self.height, self.width, 2).astype(np.float32)
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy], axis=-1).astype(np.float32)


@dataclass
class VoxelCloud:
    coords: np.ndarray  # (M, 3) int32 voxel indices, unique, lexicographically sorted
    xyz: np.ndarray  # (M, 3) float32 mean position of the points in each voxel, metres, camera frame
    rgb: np.ndarray  # (M, 3) uint8 mean colour (zeros when the episode has no colour stream)

    def __len__(self) -> int:
        return len(self.coords)


def depth_to_points(depth: np.ndarray, camera: PinholeCamera, workspace_min=None, workspace_max=None):
    """Back-project a depth image (H, W) in depth units -> ((N, 3) float32 camera-frame points, (N,) flat pixel
    indices). Zero depth is "no return" and dropped; with a workspace box only points inside it are returned
    (z is tested first, so most pixels never get x/y computed)."""
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the calibration says "
            f"{camera.width}x{camera.height}; record depth registered to the calibrated camera"
        )
    z = depth.reshape(-1).astype(np.float32) * np.float32(camera.depth_scale_m)
    keep = z > 0
    if workspace_min is not None:
        keep &= (z >= workspace_min[2]) & (z <= workspace_max[2])
    index = np.flatnonzero(keep)
    z = z[index]
    rays = camera.rays.reshape(-1, 2)[index]
    points = np.empty((len(index), 3), dtype=np.float32)
    points[:, 0] = rays[:, 0] * z
    points[:, 1] = rays[:, 1] * z
    points[:, 2] = z
    if workspace_min is not None:
        inside = (
            (points[:, 0] >= workspace_min[0])
            & (points[:, 0] <= workspace_max[0])
            & (points[:, 1] >= workspace_min[1])
            & (points[:, 1] <= workspace_max[1])
        )
        points, index = points[inside], index[inside]
    return points, index


def voxel_keys(cells: np.ndarray) -> np.ndarray:
    """(N, 3) integer-valued voxel coordinates (any numeric dtype) -> (N,) int64 keys that sort in (x, y, z)
    lexicographic order. One float64 product with the fields' place values: every partial sum is an integer below
    2**45, so it is exact, and it takes half the time of shifting and or-ing int64 columns."""
    shifted = cells + cells.dtype.type(_KEY_OFFSET)
    return (shifted @ _KEY_PLACE_VALUES).astype(np.int64)


def voxelize(points: np.ndarray, colors: np.ndarray | None, voxel_size: float, reduce: str = "mean"):
    """Points (N, 3) m (+ colours (N, 3), any dtype) -> (coords (M, 3) int32 sorted unique, xyz (M, 3) float32,
    colour (M, 3) float32 or None, points per voxel (M,) int64).

    ``reduce="mean"``: each voxel's mean point and colour (open3d's voxel_down_sample; building clouds from depth).
    ``reduce="first"``: the voxel's first point, as MinkowskiEngine's default quantisation (one point per voxel kept)
    that RISE applies to its augmented, already voxelised clouds; used to re-voxelise augmented samples (after a
    +-30 deg rotation of a 5 mm cloud about a quarter of its points fall in a voxel another point holds), where the
    averaging pass was most of a sample's time."""
    if reduce not in ("mean", "first"):
        raise ValueError(f"reduce must be 'mean' or 'first', got {reduce!r}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    n = len(points)
    if n == 0:
        empty = np.zeros((0, 3), np.float32)
        return np.zeros((0, 3), np.int32), empty, (None if colors is None else empty.copy()), np.zeros(0, np.int64)
    if not np.isfinite(points).all():
        raise ValueError("points contain non-finite values; drop invalid depth pixels before voxelising")
    cells = np.floor(points / np.float32(voxel_size))
    if cells.max() >= _KEY_OFFSET or cells.min() < -_KEY_OFFSET:
        raise ValueError(f"a point lies {_KEY_OFFSET} or more voxels from the camera; crop the cloud to the "
                         "workspace first")
    grid = cells.astype(np.int32)
    keys = voxel_keys(cells)
    if n <= _INDEX_MASK:
        keys <<= _INDEX_BITS
        keys |= np.arange(n, dtype=np.int64)
        packed = np.sort(keys)
        order, keys = packed & _INDEX_MASK, packed >> _INDEX_BITS
    else:
        order = np.argsort(keys, kind="stable")  # stable: the first point of a voxel comes first
        keys = keys[order]
    first = np.concatenate([[True], keys[1:] != keys[:-1]])
    starts = np.flatnonzero(first)
    counts = np.diff(np.append(starts, n))
    # (key, index) pairs sort by index within a voxel, so order[starts] is each voxel's first input point. Rows are
    # gathered with np.take(axis=0), which copies whole rows (~6x faster than fancy indexing of (N, 3) arrays), and
    # the coordinates are the kept points' own cells (no decoding of the keys).
    kept = order[starts]
    coords = np.take(grid, kept, axis=0)
    if reduce == "first":
        xyz = np.take(points, kept, axis=0).astype(np.float32, copy=False)
        return coords, xyz, (None if colors is None else np.take(colors, kept, axis=0).astype(np.float32)), counts
    # Per-voxel means without gathering the rows into sorted order: each point's voxel rank (scattered back to the
    # input order) drives one index_add over (point, channel) rows, xyz and colour together. A 4x4 transform of 30k
    # points is a fraction of a millisecond; the gather + np.add.reduceat over strided (N, 3) rows this replaces
    # took 2-4 ms per call and most of an augmented sample's time (issue 11, benchmarks/policy_data.py).
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.cumsum(first) - 1
    values = points if colors is None else np.concatenate([points, colors], axis=1, dtype=np.float32)
    sums = torch.zeros((len(starts), values.shape[1]), dtype=torch.float32)
    sums.index_add_(0, torch.from_numpy(rank), torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32)))
    means = sums.numpy() / counts[:, None].astype(np.float32)
    xyz, rgb = means[:, :3], (None if colors is None else means[:, 3:])
    return coords, xyz, rgb, counts


def cloud_from_rgbd(
    depth: np.ndarray, color: np.ndarray | None, camera: PinholeCamera, workspace_min, workspace_max, voxel_size: float
) -> VoxelCloud:
    """One RGB-D frame -> the cropped, voxelised camera-frame cloud."""
    points, index = depth_to_points(depth, camera, workspace_min, workspace_max)
    colors = None
    if color is not None:
        if color.shape[:2] != depth.shape:
            raise ValueError(
                f"colour image {color.shape[1]}x{color.shape[0]} does not match depth "
                f"{depth.shape[1]}x{depth.shape[0]}; record colour registered to depth"
            )
        colors = color.reshape(-1, 3)[index]
    coords, xyz, rgb, _ = voxelize(points, colors, voxel_size)
    if rgb is None:
        rgb_u8 = np.zeros((len(coords), 3), np.uint8)
    else:
        rgb_u8 = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return VoxelCloud(coords, xyz, rgb_u8)


def cloud_features(xyz: np.ndarray, rgb: np.ndarray | None, use_color: bool, color_mean, color_std) -> np.ndarray:
    """Sparse-encoder input features: xyz in metres (C=3), or xyz + ImageNet-normalised rgb (C=6)."""
    if not use_color:
        return np.ascontiguousarray(xyz, dtype=np.float32)
    # (rgb / 255 - mean) / std as one multiply and one add per colour column, written into the output. Column by
    # column, the xyz copy too: an (M, 3) block (a broadcast, or a copy into (M, 6) rows) runs numpy's inner loop 3
    # elements at a time, 3-4x slower (issue 11).
    std = np.asarray(color_std, np.float32)
    scale, offset = np.float32(1.0 / 255.0) / std, -np.asarray(color_mean, np.float32) / std
    out = np.empty((len(xyz), 6), dtype=np.float32)
    for channel in range(3):
        out[:, channel] = xyz[:, channel]
        column = out[:, 3 + channel]
        np.multiply(rgb[:, channel], scale[channel], out=column, casting="unsafe")
        column += offset[channel]
    return out
