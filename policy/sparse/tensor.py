"""SparseTensor and the coordinate manager that caches coordinate sets and kernel maps.

Semantics follow MinkowskiEngine, which RISE was written against:
- coordinates are integer voxel indices (batch, x, y, z) at the input resolution; a tensor at *tensor stride* s holds
  coordinates that are multiples of s (floor(c / s) * s), so positions stay comparable across resolutions;
- a stride-1 convolution keeps the input coordinates (submanifold);
- a strided convolution's output coordinates are the unique floor(c / (s * stride)) * (s * stride) of its input;
- kernel offsets are {-(k // 2) .. k // 2} for odd k and {0 .. k - 1} for even k, scaled by s * dilation, and
  out[o] = sum_d W[d] in[o + d] (cross-correlation, as torch.nn.Conv3d).
Every tensor derived from one input shares a CoordinateManager, so each coordinate set and kernel map is built once
per forward pass and reused by every layer that needs it (e.g. a block's strided conv and its 1x1 shortcut).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

from policy.sparse.hashing import (
    MAX_ABS_INPUT_COORDINATE,
    NOT_FOUND,
    CoordinateIndex,
    check_coordinates,
    encode,
)

# Dense lookup tables up to 2**25 cells (128 MiB of int32) replace the sorted-key search for kernel maps.
DENSE_GRID_MAX_CELLS = 1 << 25


def kernel_offsets(kernel_size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(K, 3) int64 offsets in units of the input tensor stride, x-major then y then z (matches Conv3d weight order)."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    if kernel_size % 2 == 1:
        axis = range(-(kernel_size // 2), kernel_size // 2 + 1)
    else:
        axis = range(kernel_size)
    return torch.tensor(list(itertools.product(axis, axis, axis)), dtype=torch.int64, device=device)


@dataclass
class KernelMap:
    """For each output row and kernel offset, the input row it reads (or -1).

    ``neighbours`` is (N_out, K). ``pairs(k)`` gives the matching (in_rows, out_rows) of one offset, built on demand
    and cached, for the gather-matmul-scatter path.
    """

    neighbours: torch.Tensor
    num_inputs: int
    _pairs: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    _flat_pairs: tuple[torch.Tensor, torch.Tensor] | None = None
    # Per-backend derived layouts of this map (e.g. spconv's padded pair table), built once.
    backend_cache: dict[str, object] = field(default_factory=dict)

    @property
    def kernel_volume(self) -> int:
        return self.neighbours.shape[1]

    @property
    def num_outputs(self) -> int:
        return self.neighbours.shape[0]

    def padded_rows(self) -> torch.Tensor:
        """``neighbours`` with missing entries pointing at row N_in (a zero row appended by im2col)."""
        if "padded_rows" not in self.backend_cache:
            self.backend_cache["padded_rows"] = torch.where(
                self.neighbours == NOT_FOUND, self.num_inputs, self.neighbours
            )
        return self.backend_cache["padded_rows"]

    def pairs(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        if k not in self._pairs:
            column = self.neighbours[:, k]
            out_rows = torch.nonzero(column != NOT_FOUND, as_tuple=True)[0]
            self._pairs[k] = (column[out_rows], out_rows)
        return self._pairs[k]

    def flat_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All (in_rows, out_rows) pairs over every offset, for pooling."""
        if self._flat_pairs is None:
            present = self.neighbours != NOT_FOUND
            out_rows = torch.nonzero(present, as_tuple=True)[0]
            self._flat_pairs = (self.neighbours[present], out_rows)
        return self._flat_pairs

    def pair_counts(self) -> torch.Tensor:
        return (self.neighbours != NOT_FOUND).sum(dim=0)


class CoordinateManager:
    """Coordinate sets (one per tensor stride) and kernel maps of one batched input."""

    def __init__(self, coords: torch.Tensor, batch_size: int | None = None):
        check_coordinates(coords)
        self.device = coords.device
        if batch_size is None:
            batch_size = int(coords[:, 0].max()) + 1 if coords.shape[0] else 0
        elif coords.shape[0] and int(coords[:, 0].max()) >= batch_size:
            raise ValueError(f"batch index {int(coords[:, 0].max())} >= batch_size {batch_size}")
        self.batch_size = batch_size
        self._sets: dict[int, CoordinateIndex] = {1: CoordinateIndex(coords, validate=False)}
        self._kernel_maps: dict[tuple[int, int, int, int], KernelMap] = {}

    def index(self, stride: int) -> CoordinateIndex:
        if stride not in self._sets:
            raise KeyError(f"no coordinate set at tensor stride {stride}; known strides {sorted(self._sets)}")
        return self._sets[stride]

    def coordinates(self, stride: int) -> torch.Tensor:
        return self.index(stride).coords

    def strided_set(self, in_stride: int, out_stride: int) -> CoordinateIndex:
        """The coordinate set at ``out_stride``, derived from the set at ``in_stride`` if not built yet."""
        if out_stride % in_stride:
            raise ValueError(f"output stride {out_stride} must be a multiple of input stride {in_stride}")
        if out_stride not in self._sets:
            src = self.index(in_stride).coords.long()
            rounded = src.clone()
            rounded[:, 1:] = torch.div(src[:, 1:], out_stride, rounding_mode="floor") * out_stride
            self._sets[out_stride] = CoordinateIndex.from_sorted_keys(torch.unique(encode(rounded)))
        return self._sets[out_stride]

    def kernel_map(self, in_stride: int, out_stride: int, kernel_size: int, dilation: int = 1) -> KernelMap:
        key = (in_stride, out_stride, kernel_size, dilation)
        if key not in self._kernel_maps:
            in_index = self.index(in_stride)
            out_index = self.strided_set(in_stride, out_stride)
            # Offsets in units of the input stride; every input and output coordinate is a multiple of it.
            offsets = kernel_offsets(kernel_size, self.device) * dilation
            if int(offsets.abs().max()) * in_stride >= MAX_ABS_INPUT_COORDINATE:
                raise ValueError("kernel reach (kernel_size * stride * dilation) exceeds the coordinate range")
            neighbours = self._grid_lookup(in_stride, in_index, out_index.coords, offsets)
            if neighbours is None:
                query = out_index.coords.long()[:, None, :].repeat(1, offsets.shape[0], 1)
                query[:, :, 1:] += offsets[None] * in_stride
                neighbours = in_index.lookup(query)
            self._kernel_maps[key] = KernelMap(neighbours, num_inputs=len(in_index))
        return self._kernel_maps[key]

    def _grid_lookup(
        self, in_stride: int, in_index: CoordinateIndex, out_coords: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor | None:
        """Kernel-map lookup through a dense table over the bounding box (in units of ``in_stride``).

        A query's table index is linear in its coordinates, so index(o + d) = index(o) + index(d): the whole map is
        one broadcast add and one gather. Returns None when the box would exceed DENSE_GRID_MAX_CELLS (the caller
        then falls back to the sorted-key search)."""
        if len(in_index) == 0 or out_coords.shape[0] == 0:
            return None
        grid_in = torch.div(in_index.coords[:, 1:].long(), in_stride, rounding_mode="floor")
        grid_out = torch.div(out_coords[:, 1:].long(), in_stride, rounding_mode="floor")
        bounds = torch.stack(
            [grid_in.min(0).values, grid_in.max(0).values, grid_out.min(0).values, grid_out.max(0).values]
        ).tolist()
        reach_lo, reach_hi = offsets.min(0).values.tolist(), offsets.max(0).values.tolist()
        lo = [min(bounds[0][a], bounds[2][a] + reach_lo[a]) for a in range(3)]
        hi = [max(bounds[1][a], bounds[3][a] + reach_hi[a]) for a in range(3)]
        dims = [top - bottom + 1 for bottom, top in zip(lo, hi)]
        cells = self.batch_size * dims[0] * dims[1] * dims[2]
        if cells > DENSE_GRID_MAX_CELLS:
            return None
        origin = torch.tensor(lo, device=self.device)
        weights = torch.tensor([dims[1] * dims[2], dims[2], 1], device=self.device)
        volume = dims[0] * dims[1] * dims[2]

        def linear(coords: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
            return coords[:, 0].long() * volume + ((grid - origin) * weights).sum(1)

        table = torch.full((cells,), NOT_FOUND, dtype=torch.int32, device=self.device)
        table[linear(in_index.coords, grid_in)] = torch.arange(len(in_index), device=self.device, dtype=torch.int32)
        query = linear(out_coords, grid_out)[:, None] + (offsets * weights).sum(1)[None, :]
        return table[query].long()

    def to(self, device: torch.device | str) -> "CoordinateManager":
        moved = CoordinateManager.__new__(CoordinateManager)
        moved.device = torch.device(device)
        moved.batch_size = self.batch_size
        moved._sets = {s: CoordinateIndex(i.coords.to(device), validate=False) for s, i in self._sets.items()}
        moved._kernel_maps = {}
        return moved


class SparseTensor:
    """Features on a set of voxels: ``feats`` (N, C) rows aligned with ``coords`` (N, 4) = (batch, x, y, z)."""

    __slots__ = ("feats", "manager", "stride")

    def __init__(self, feats: torch.Tensor, manager: CoordinateManager, stride: int = 1):
        n = len(manager.index(stride))
        if feats.dim() != 2 or feats.shape[0] != n:
            raise ValueError(f"features must have shape ({n}, C) to match the coordinates; got {tuple(feats.shape)}")
        self.feats = feats
        self.manager = manager
        self.stride = stride

    @classmethod
    def from_coords(cls, coords: torch.Tensor, feats: torch.Tensor, batch_size: int | None = None) -> "SparseTensor":
        """A stride-1 tensor from batched integer coordinates (N, 4) and features (N, C) on the same device."""
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"{coords.shape[0]} coordinates but {feats.shape[0]} feature rows")
        if feats.device != coords.device:
            raise ValueError(f"coordinates on {coords.device} but features on {feats.device}; move both")
        return cls(feats, CoordinateManager(coords, batch_size), 1)

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coordinates(self.stride)

    @property
    def batch_indices(self) -> torch.Tensor:
        return self.coords[:, 0].long()

    @property
    def batch_size(self) -> int:
        return self.manager.batch_size

    @property
    def num_channels(self) -> int:
        return self.feats.shape[1]

    def __len__(self) -> int:
        return self.feats.shape[0]

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same coordinates, new features."""
        return SparseTensor(feats, self.manager, self.stride)

    def _check_same_coordinates(self, other: "SparseTensor") -> None:
        if other.manager is not self.manager or other.stride != self.stride:
            raise ValueError(
                "sparse tensors have different coordinate sets; only tensors derived from the same input at the "
                "same tensor stride can be combined"
            )

    def __add__(self, other: "SparseTensor") -> "SparseTensor":
        self._check_same_coordinates(other)
        return self.replace(self.feats + other.feats)

    def cat(self, other: "SparseTensor") -> "SparseTensor":
        """Channel-wise concatenation."""
        self._check_same_coordinates(other)
        return self.replace(torch.cat([self.feats, other.feats], dim=1))

    def to(self, device: torch.device | str) -> "SparseTensor":
        return SparseTensor(self.feats.to(device), self.manager.to(device), self.stride)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(n={len(self)}, channels={self.num_channels}, stride={self.stride}, "
            f"batch_size={self.batch_size}, device={self.feats.device})"
        )
