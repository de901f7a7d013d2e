"""voxtau: exact and learned throughput of voxelised translucent media, on NumPy arrays."""

from os import PathLike
from typing import Dict, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
_Box = Tuple[float, float, float, float, float, float]
_Rays = Union[npt.NDArray[np.float64], npt.NDArray[np.float32]]

class Grid:
    """A σ_t grid: (nz, ny, nx) voxels of extinction (1/world units) over an axis-aligned box,
    held dense, sparse (its occupied 8³ bricks, when the dense array would be large) or as a
    compact file read through a cache, as `voxtau` holds it."""

    def __init__(
        self,
        sigma: Union[npt.NDArray[np.float32], npt.NDArray[np.float64]],
        lo: Tuple[float, float, float] = (0.0, 0.0, 0.0),
        hi: Tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> None: ...
    @property
    def sigma(self) -> npt.NDArray[np.float32]:
        """σ_t as a new (nz, ny, nx) float32 array; ValueError naming the bytes it would need
        when the dense array does not fit the memory budget."""
    @property
    def storage(self) -> str:
        """How the grid is held: "dense", "sparse" or "compact"."""
    @property
    def resolution(self) -> Tuple[int, int, int]:
        """Voxels along x, y, z."""
    @property
    def lo(self) -> Tuple[float, float, float]: ...
    @property
    def hi(self) -> Tuple[float, float, float]: ...
    def write(self, path: _Path) -> None:
        """Writes .vol, .npy, .vdb or a lossless .vtx (by extension), atomically."""
    def encode(
        self,
        path: _Path,
        *,
        max_bytes: Optional[int] = None,
        max_error: Optional[float] = None,
        lossless: bool = False,
    ) -> Dict[str, float]:
        """Writes a compact .vtx at exactly one rate control, as `voxtau encode`; its report."""
    def trace(self, rays: _Rays, samples: int = 1) -> npt.NDArray[np.float64]:
        """Exact throughput of (n, 6) rays: (n, 3) of τ, optical depth, occluded (0/1). For
        (n, 7) beams (the width last): the mean τ of samples × samples stratified rays, −ln of
        it and the occluded fraction."""
    def render(
        self, phi: float, theta: float, width: int, height: int, samples: int = 1
    ) -> npt.NDArray[np.float32]:
        """τ of an orthographic view under a light from (φ, θ) degrees: (height, width)."""

class Compositor:
    """The neural compositor (or the linear code) over a grid, at the CLI's defaults."""

    def __init__(
        self,
        grid: Grid,
        method: str = "neural",
        model: Optional[_Path] = None,
        brick: int = 8,
        latent_bits: int = 8,
        max_bytes: Optional[int] = None,
        out_of_domain: str = "exact",
    ) -> None: ...
    def trace(self, rays: _Rays, samples: int = 1) -> npt.NDArray[np.float64]: ...
    def render(
        self, phi: float, theta: float, width: int, height: int, samples: int = 1
    ) -> npt.NDArray[np.float32]: ...
    @property
    def stats(self) -> Dict[str, int]: ...

class Lod:
    """A level-of-detail method over a grid, as `voxtau trace --method METHOD`: "lod" (the
    default, non-learned, as "lod-table"), "lod-learned" (the built-in model, or `model`),
    "lod-mip", "lod-table" or "lod-gamma". A grid read from a .vtx with stored levels gives
    "lod-learned" its codes."""

    def __init__(self, grid: Grid, method: str = "lod", model: Optional[_Path] = None) -> None: ...
    def trace(self, rays: _Rays, samples: int = 1) -> npt.NDArray[np.float64]:
        """(n, 7) beams: (n, 3) of mean τ, −ln τ, occluded fraction, each beam split into
        samples × samples sub-beams; (n, 6) rays are traced exactly."""
    def render(
        self,
        phi: float,
        theta: float,
        width: Optional[int] = None,
        height: Optional[int] = None,
        *,
        footprint: Optional[float] = None,
        samples: int = 1,
    ) -> npt.NDArray[np.float32]:
        """τ of a view, each pixel a beam: width × height pixels, or pixels footprint voxels
        wide covering the grid."""

def read_grid(
    path: _Path, bounds: Optional[_Box] = None, vdb_grid: Optional[str] = None
) -> Grid:
    """Reads .vol, .vtx (decoded), .npy (over bounds, the unit cube by default) or .vdb
    (grid vdb_grid)."""

def voxelize(
    mesh_path: _Path,
    res: int,
    mode: str = "solid",
    sigma: float = 1.0,
    bounds: Optional[_Box] = None,
) -> Grid:
    """Voxelises an OBJ mesh as `voxtau voxelize` does."""
