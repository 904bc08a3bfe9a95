"""TSDF fusion with Open3D's tensor ``VoxelBlockGrid`` (CPU or CUDA), streaming and chunked.

Per view: its own pinhole K (rescaled to the depth map's size), its own image size, its own pose; depth
maps are read one at a time.  Open3D's integration samples pixel ``floor(u)`` of ``u = fx x / z + cx``
(measured: fusing exact synthetic depth is half a pixel off with integer-centre K), which is COLMAP's
convention, so the COLMAP K is passed unchanged.  Sizes are in scene units or derived from the scene's extent (the SfM
scale is arbitrary when the poses are unknown):

* voxel = ``voxel_size`` or robust diagonal of the SfM points / ``voxel_divisions`` (the release's res/512),
  but never finer than ``min_voxel_footprint`` x the pixel footprint at the median camera distance;
* truncation = ``trunc_voxels`` x voxel;  depth cut-off = ``depth_max`` or ``depth_max_factor`` x the farthest a
  view must see (:func:`murre.fusion.views.default_depth_max`: the diagonal, or farther for cameras outside the scene).

Optional per-pixel weights from the ensemble uncertainty ``u`` (same units as depth):
``w = 1 / (1 + (u / (uncertainty_scale * truncation))^2)``; pixels with ``w < min_pixel_weight`` are skipped.
Unweighted views use Open3D's native integration; weighted ones a device-agnostic torch implementation of
the same update on the grid's own buffers.

Two passes over the views: the first collects the voxel blocks every view touches (so the grid is
allocated once at its final size: memory is the volume, independent of the number of views); when the
blocks exceed ``max_blocks`` (default: from ``max_memory_gb``) the scene is split into spatial chunks
(k-d splits of the block set) fused one after the other, each with a one-block margin so the marching
cubes triangles of neighbouring chunks meet exactly (duplicate border vertices are merged).

Open3D's limit: ``extract_triangle_mesh`` indexes a ``(blocks, r, r, r, 4)`` int32 scratch array with
32-bit byte offsets (``index_t = int`` in its kernels), so a grid with more than
``2^31 / (16 r^3)`` active blocks (32,768 at the default ``r = 16``) crashes with SIGSEGV.  Measured
with Open3D 0.20: 32,768 blocks of 16^3 mesh, 32,769 crash; 4,096 / 4,097 at 32^3.  Every grid here,
margin included, holds at most :data:`OPEN3D_SAFE_FRACTION` of that (:func:`max_grid_blocks`),
whatever ``max_memory_gb`` / ``max_blocks`` allow.

The mesh comes in a canonical order (vertices sorted by position, triangles by vertex index): Open3D's
parallel block allocation orders its marching-cubes output differently on every run.

Floater removal generalises the release's: a mesh vertex integrated from fewer than ``floater_min_weight``
views (its TSDF weight without per-pixel weights; with them, a separate per-voxel view count)
although more than ``floater_min_views`` views see it (it projects inside that view's image, in front of
the camera, within the depth cut-off, and with ``floater_occlusion`` not behind the view's depth by more
than the truncation) is inconsistent and dropped.  ``min_component_triangles`` optionally drops small
connected components.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np

from murre.core.errors import ConfigError
from murre.fusion.ply import write_mesh_ply
from murre.fusion.views import Bounds, FusionView, default_depth_max
from murre.scene import SceneError

__all__ = ["TsdfOptions", "TsdfGeometry", "FusedMesh", "resolve_geometry", "fuse_tsdf", "resolve_device",
           "BYTES_PER_VOXEL", "open3d_block_limit", "max_grid_blocks", "plan_chunks", "OPEN3D_SAFE_FRACTION"]

BYTES_PER_VOXEL = 4 + 4 + 12  # tsdf, weight, colour (float32)
#: share of Open3D's hard limit a grid may use (headroom for other 32-bit offsets in other Open3D versions)
OPEN3D_SAFE_FRACTION = 7 / 8


def open3d_block_limit(block_resolution: int) -> int:
    """Most active blocks Open3D's marching cubes survives: ``blocks * r^3 * 16 bytes <= 2^31`` (its int32
    scratch array is addressed with 32-bit byte offsets; see the module docstring)."""
    return 2 ** 31 // (16 * int(block_resolution) ** 3)


def max_grid_blocks(block_resolution: int) -> int:
    """Most blocks one grid of this module holds (margin included): safely under :func:`open3d_block_limit`."""
    return int(OPEN3D_SAFE_FRACTION * open3d_block_limit(block_resolution))


@dataclass
class TsdfOptions:
    voxel_size: float | None = None  # scene units; None: derived from the scene's extent
    voxel_divisions: int = 512  # derived voxel = robust scene diagonal / voxel_divisions
    min_voxel_footprint: float = 1.0  # derived voxel >= this x pixel footprint at the median camera distance (0: off)
    trunc_voxels: float = 4.0  # truncation distance in voxels
    depth_max: float | None = None  # scene units; None: depth_max_factor x murre.fusion.views.default_depth_max
    depth_max_factor: float = 1.0
    block_resolution: int = 16  # voxels per block side
    weight_threshold: float = 1.5  # marching cubes uses voxels with (weighted) view count > this
    uncertainty_weights: bool = True  # per-pixel weights from WORK/depth/<name>.uncertainty.npy when present
    uncertainty_scale: float = 0.5
    min_pixel_weight: float = 0.05
    floater_min_weight: float = 3.0  # floater removal (0 disables): weight below this ...
    floater_min_views: int = 3  # ... although seen by more than this many views
    floater_occlusion: bool = True  # a view behind whose depth the vertex lies does not see it
    min_component_triangles: int = 0  # drop connected components with fewer triangles (0: keep all)
    device: str = "auto"  # auto | CPU:0 | CUDA:0 ...
    max_blocks: int | None = None  # blocks per chunk; None: from max_memory_gb
    max_memory_gb: float = 4.0

    def validate(self) -> None:
        if self.voxel_size is not None and not (self.voxel_size > 0 and math.isfinite(self.voxel_size)):
            raise ValueError(f"fusion voxel_size must be a positive number or null, got {self.voxel_size!r}")
        if self.voxel_divisions < 1:
            raise ValueError(f"fusion voxel_divisions must be >= 1, got {self.voxel_divisions}")
        if not self.trunc_voxels > 0:
            raise ValueError(f"fusion trunc_voxels must be > 0, got {self.trunc_voxels}")
        if self.depth_max is not None and not self.depth_max > 0:
            raise ValueError(f"fusion depth_max must be > 0 or null, got {self.depth_max}")
        if self.block_resolution not in (4, 8, 16, 32):
            raise ValueError(f"fusion block_resolution must be 4, 8, 16 or 32, got {self.block_resolution}")
        if self.max_blocks is not None and self.max_blocks < 1:
            raise ValueError(f"fusion max_blocks must be >= 1 or null, got {self.max_blocks}")
        if not (self.max_memory_gb > 0 and math.isfinite(self.max_memory_gb)):
            raise ValueError(f"fusion max_memory_gb must be a positive number, got {self.max_memory_gb!r}")
        for name in ("depth_max_factor", "uncertainty_scale"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"fusion {name} must be a positive number, got {v!r}")
        for name in ("min_voxel_footprint", "weight_threshold", "floater_min_weight"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"fusion {name} must be a number >= 0, got {v!r}")
        if not 0 <= self.min_pixel_weight <= 1:
            raise ValueError(f"fusion min_pixel_weight must be in [0, 1], got {self.min_pixel_weight!r}")
        for name in ("floater_min_views", "min_component_triangles"):
            if getattr(self, name) < 0:
                raise ValueError(f"fusion {name} must be >= 0, got {getattr(self, name)!r}")

    def blocks_per_chunk(self) -> int:
        """Blocks one grid may hold: ``max_blocks`` or what ``max_memory_gb`` allows, never more than
        :func:`max_grid_blocks` (Open3D's int32 limit)."""
        if self.max_blocks is not None:
            want = int(self.max_blocks)
        else:
            per_block = (BYTES_PER_VOXEL + 4 * self.uncertainty_weights) * self.block_resolution ** 3 + 64
            want = max(1, int(self.max_memory_gb * 2 ** 30 / per_block))
        return min(want, max_grid_blocks(self.block_resolution))


@dataclass(frozen=True)
class TsdfGeometry:
    voxel_size: float
    trunc: float
    depth_max: float

    @property
    def trunc_voxels(self) -> float:
        return self.trunc / self.voxel_size


@dataclass
class FusedMesh:
    vertices: np.ndarray  # (V, 3) float32, scene coordinates
    triangles: np.ndarray  # (F, 3) int32
    colors: np.ndarray | None  # (V, 3) float32 in [0, 1]
    normals: np.ndarray | None
    stats: dict = field(default_factory=dict)

    def write(self, path) -> None:
        write_mesh_ply(path, self.vertices, self.triangles, self.colors, self.normals)

    def canonical(self) -> "FusedMesh":
        """The same mesh with vertices sorted by position and triangles by their (rotated) vertex indices:
        Open3D's parallel block allocation orders the marching-cubes output differently between runs."""
        V, F = self.vertices, self.triangles
        if len(V) == 0:
            return self
        order = np.lexsort((V[:, 2], V[:, 1], V[:, 0]))
        rank = np.empty(len(V), np.int64)
        rank[order] = np.arange(len(V))
        T = rank[F] if len(F) else np.zeros((0, 3), np.int64)
        if len(T):  # rotate each triangle to start at its smallest index (orientation kept), then sort
            r = np.argmin(T, axis=1)
            T = np.stack([T[np.arange(len(T)), (r + k) % 3] for k in range(3)], 1)
            T = T[np.lexsort((T[:, 2], T[:, 1], T[:, 0]))]
        pick = lambda a: None if a is None else a[order]  # noqa: E731
        return FusedMesh(V[order], T.astype(np.int32), pick(self.colors), pick(self.normals), dict(self.stats))


def resolve_device(name: str | None = "auto"):
    """An Open3D device: "auto" (CUDA:0 when Open3D has CUDA, else CPU:0), "cpu", "cuda", "cuda:N", "CPU:0"..."""
    import open3d.core as o3c

    cuda = False
    try:
        cuda = bool(o3c.cuda.is_available())
    except Exception:
        pass
    if name in (None, "auto"):
        return o3c.Device("CUDA:0" if cuda else "CPU:0")
    kind, _, idx = str(name).partition(":")
    kind = kind.upper()
    if kind not in ("CPU", "CUDA"):
        raise ValueError(f"fusion device must be auto, cpu, cuda or cuda:N, got {name!r}")
    if kind == "CUDA" and not cuda:
        raise SceneError(f"fusion device {name!r} requested but Open3D has no CUDA here")
    return o3c.Device(f"{kind}:{int(idx or 0)}")


def _torch_cuda() -> bool:
    try:
        import torch

        return bool(torch.cuda.is_available())
    except Exception:  # pragma: no cover
        return False


def resolve_geometry(views: Sequence[FusionView], bounds: Bounds, options: TsdfOptions) -> TsdfGeometry:
    """Voxel size, truncation and depth cut-off in scene units (see module docstring)."""
    diag = bounds.diagonal
    if options.voxel_size is not None:
        voxel = float(options.voxel_size)
    else:
        voxel = diag / options.voxel_divisions
        if options.min_voxel_footprint > 0 and views:
            dist = np.median([np.linalg.norm(v.center - bounds.center) for v in views])
            focal = np.median([0.5 * (v.K[0, 0] + v.K[1, 1]) for v in views])
            voxel = max(voxel, options.min_voxel_footprint * dist / max(focal, 1e-9))
    depth_max = (float(options.depth_max) if options.depth_max is not None
                 else default_depth_max(views, bounds, options.depth_max_factor))
    blocks = (diag + depth_max) / (voxel * options.block_resolution)  # block coordinates: 21 bits per axis
    if not blocks < MAX_BLOCKS_PER_AXIS:
        key = "fusion.tsdf.voxel_size" if options.voxel_size is not None else "fusion.tsdf.voxel_divisions"
        value = options.voxel_size if options.voxel_size is not None else options.voxel_divisions
        raise ConfigError(f"{key}={value}: a voxel of {voxel:.3g} scene units is too small for this scene (diagonal "
                          f"{diag:.3g}, depth cut-off {depth_max:.3g}): {blocks:.3g} blocks per axis, the grid holds "
                          f"at most {MAX_BLOCKS_PER_AXIS}")
    return TsdfGeometry(voxel_size=voxel, trunc=options.trunc_voxels * voxel, depth_max=depth_max)


# ------------------------------------------------------------------------------------------ helpers
MAX_BLOCKS_PER_AXIS = 1 << 20  # the block keys' range per axis (see _keys): a voxel must fit the scene in it


def _keys(blocks: np.ndarray) -> np.ndarray:
    """int64 keys of (N, 3) int block coordinates (21 bits per axis, offset)."""
    b = np.asarray(blocks, np.int64) + (1 << 20)
    return (b[:, 0] << 42) | (b[:, 1] << 21) | b[:, 2]


def _unkeys(keys: np.ndarray) -> np.ndarray:
    """(N, 3) int32 block coordinates of :func:`_keys` keys."""
    off, m = 1 << 20, (1 << 21) - 1
    k = np.asarray(keys, np.int64)
    return np.stack([(k >> 42) - off, ((k >> 21) & m) - off, (k & m) - off], 1).astype(np.int32)


def _isin_sorted(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), bool)
    i = np.clip(np.searchsorted(sorted_keys, keys), 0, len(sorted_keys) - 1)
    return sorted_keys[i] == keys


def _split_blocks(blocks: np.ndarray, max_blocks: int) -> list[np.ndarray]:
    """k-d split of a block set along the longest axis at the median until every part <= max_blocks."""
    out, todo = [], [blocks]
    while todo:
        b = todo.pop()
        if len(b) <= max_blocks:
            out.append(b)
            continue
        ext = b.max(0) - b.min(0)
        ax = int(np.argmax(ext))
        med = np.median(b[:, ax])
        left = b[:, ax] < med
        if left.all() or not left.any():
            left = b[:, ax] <= med
            if left.all() or not left.any():  # cannot split further
                out.append(b)
                continue
        todo += [b[~left], b[left]]
    return out


def _dilate(blocks: np.ndarray) -> np.ndarray:
    offs = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)
    d = (blocks[:, None, :] + offs[None]).reshape(-1, 3)
    return np.unique(d, axis=0)


def plan_chunks(blocks: np.ndarray, max_blocks: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Spatial chunks of a block set: ``(core blocks, sorted keys of the blocks its grid holds)``.

    One chunk holds every block when they fit; otherwise each core is a k-d part and its grid also
    holds the touched blocks one block around it (the margin marching cubes needs).  Every grid holds
    at most ``max_blocks`` blocks, margin included: a part whose margin pushes it over is split again."""
    all_keys = np.sort(_keys(blocks))
    if len(blocks) <= max_blocks:
        return [(blocks, all_keys)]
    out, todo = [], [(blocks, max_blocks)]
    while todo:
        part, target = todo.pop()
        for core in _split_blocks(part, max(1, target)):
            allowed = np.sort(_keys(_dilate(core)))
            allowed = allowed[_isin_sorted(allowed, all_keys)]
            if len(allowed) <= max_blocks:
                out.append((core, allowed))
            elif len(core) == 1:  # cannot happen for max_blocks >= 27 (a block and its 26 neighbours)
                raise SceneError(f"TSDF fusion: chunks of {max_blocks} blocks are too small for a one-block margin")
            else:
                todo.append((core, max(1, int(len(core) * max_blocks / len(allowed) * 0.9))))
    return out


class _Grid:
    """One VoxelBlockGrid and the integration of views into it."""

    def __init__(self, geom: TsdfGeometry, options: TsdfOptions, device, capacity: int, with_count: bool = False):
        import open3d as o3d
        import open3d.core as o3c

        self.o3d, self.o3c = o3d, o3c
        self.geom, self.opt, self.device = geom, options, device
        self.res = options.block_resolution
        # with per-pixel weights, "count" keeps the number of views integrated (for the floater test)
        self.with_count = with_count
        names = ("tsdf", "weight", "color") + (("count",) if with_count else ())
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=names, attr_dtypes=(o3c.float32,) * len(names), attr_channels=((1), (1), (3), (1))[:len(names)],
            voxel_size=geom.voxel_size, block_resolution=self.res, block_count=max(int(capacity), 16), device=device)

    def frustum_blocks(self, depth: np.ndarray, K: np.ndarray, ext: np.ndarray) -> np.ndarray:
        o3c = self.o3c
        if not ((depth > 0) & (depth <= self.geom.depth_max)).any():
            return np.zeros((0, 3), np.int32)
        img = self.o3d.t.geometry.Image(o3c.Tensor(depth).to(self.device))
        try:
            bc = self.vbg.compute_unique_block_coordinates(img, o3c.Tensor(K), o3c.Tensor(ext), 1.0,
                                                           self.geom.depth_max, self.geom.trunc_voxels)
        except RuntimeError as e:  # Open3D aborts when no block is touched (e.g. everything behind the camera)
            if "No block is touched" in str(e):
                return np.zeros((0, 3), np.int32)
            raise
        return bc.cpu().numpy().astype(np.int32).reshape(-1, 3)

    def integrate(self, blocks: np.ndarray, depth: np.ndarray, color: np.ndarray | None, K: np.ndarray,
                  ext: np.ndarray, weights: np.ndarray | None) -> None:
        if len(blocks) == 0:
            return
        o3c = self.o3c
        if color is None:
            color = np.full(depth.shape + (3,), 0.5, np.float32)
        if weights is None and self.with_count:
            weights = np.ones(depth.shape, np.float32)
        if weights is None:
            bc = o3c.Tensor(np.ascontiguousarray(blocks, np.int32)).to(self.device)
            d = self.o3d.t.geometry.Image(o3c.Tensor(depth).to(self.device))
            c = self.o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color, np.float32)).to(self.device))
            Kt, Et = o3c.Tensor(K), o3c.Tensor(ext)
            self.vbg.integrate(bc, d, c, Kt, Kt, Et, 1.0, self.geom.depth_max, self.geom.trunc_voxels)
        else:
            self._integrate_weighted(blocks, depth, color, K, ext, weights)

    def _torch(self, t):
        from torch.utils.dlpack import from_dlpack

        return from_dlpack(t.to_dlpack())

    def _integrate_weighted(self, blocks, depth, color, K, ext, weights, batch: int = 128) -> None:
        import torch

        o3c = self.o3c
        hm = self.vbg.hashmap()
        bc = o3c.Tensor(np.ascontiguousarray(blocks, np.int32)).to(self.device)
        hm.activate(bc)
        buf, _ = hm.find(bc)
        tsdf = self._torch(self.vbg.attribute("tsdf")).view(-1)
        wgt = self._torch(self.vbg.attribute("weight")).view(-1)
        col = self._torch(self.vbg.attribute("color")).view(-1, 3)
        cnt = self._torch(self.vbg.attribute("count")).view(-1) if self.with_count else None
        dev = tsdf.device
        D = torch.from_numpy(depth).to(dev)
        C = torch.from_numpy(np.ascontiguousarray(color, np.float32)).to(dev).view(-1, 3) * 255.0
        Wp = torch.from_numpy(np.ascontiguousarray(weights, np.float32)).to(dev).view(-1)
        H, W = depth.shape
        R = torch.tensor(ext[:3, :3], dtype=torch.float32, device=dev)
        t = torch.tensor(ext[:3, 3], dtype=torch.float32, device=dev)
        fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        trunc, dmax = self.geom.trunc, self.geom.depth_max
        n = buf.shape[0]
        Dv, minw = D.view(-1), float(self.opt.min_pixel_weight)
        for s in range(0, n, batch):
            vc, vi = self.vbg.voxel_coordinates_and_flattened_indices(buf[s:s + batch])
            X = self._torch(vc).float()
            idx = self._torch(vi)
            Xc = torch.addmm(t, X, R.T)
            z = Xc[:, 2]
            zs = torch.where(z > 0, z, torch.ones_like(z))
            uf = Xc[:, 0] / zs * fx + cx
            vf = Xc[:, 1] / zs * fy + cy
            # as Open3D's kernel: u in [0, W - 1] (its InBoundary), pixel floor(u) (COLMAP's convention)
            ok = (z > 0) & (uf >= 0) & (uf <= W - 1) & (vf >= 0) & (vf <= H - 1)
            pix = vf.clamp(0, H - 1).long() * W + uf.clamp(0, W - 1).long()
            d = Dv[pix]
            wp = Wp[pix]
            sdf = d - z
            ok &= (d > 0) & (d <= dmax) & (sdf >= -trunc) & (wp >= minw)
            sel = ok.nonzero().squeeze(1)
            if sel.numel() == 0:
                continue
            idx, sdf, wp, pix = idx[sel].long(), sdf[sel], wp[sel], pix[sel]
            tn = torch.clamp(sdf, max=trunc) / trunc
            w0 = wgt[idx]
            w1 = w0 + wp
            tsdf[idx] = (tsdf[idx] * w0 + tn * wp) / w1
            col[idx] = (col[idx] * w0[:, None] + C[pix] * wp[:, None]) / w1[:, None]
            wgt[idx] = w1
            if cnt is not None:
                cnt[idx] += 1.0

    def extract(self):
        m = self.vbg.extract_triangle_mesh(weight_threshold=float(self.opt.weight_threshold))
        V = m.vertex.positions.cpu().numpy().astype(np.float32).reshape(-1, 3)
        F = m.triangle.indices.cpu().numpy().astype(np.int32).reshape(-1, 3) if len(V) else np.zeros((0, 3), np.int32)
        C = m.vertex.colors.cpu().numpy().astype(np.float32).reshape(-1, 3) if "colors" in m.vertex else None
        N = m.vertex.normals.cpu().numpy().astype(np.float32).reshape(-1, 3) if "normals" in m.vertex else None
        return V, F, C, N

    def vertex_weights(self, V: np.ndarray, attr: str = "weight") -> np.ndarray:
        """Attribute (TSDF weight) of the voxel nearest to each vertex (0 where the block is not allocated)."""
        if len(V) == 0:
            return np.zeros(0, np.float32)
        o3c, r = self.o3c, self.res
        vox = np.round(np.asarray(V, np.float64) / self.geom.voxel_size).astype(np.int64)
        blk = np.floor_divide(vox, r)
        loc = vox - blk * r
        buf, mask = self.vbg.hashmap().find(o3c.Tensor(blk.astype(np.int32)).to(self.device))
        buf = buf.cpu().numpy().astype(np.int64)
        mask = mask.cpu().numpy().astype(bool)
        flat = buf * r ** 3 + loc[:, 2] * r * r + loc[:, 1] * r + loc[:, 0]
        flat = np.where(mask, flat, 0)
        w = self.vbg.attribute(attr).reshape((-1,))
        got = w[o3c.Tensor(flat).to(self.device)].cpu().numpy().astype(np.float32)
        return np.where(mask, got, 0.0).astype(np.float32)


def _pixel_weights(view: FusionView, depth: np.ndarray, geom: TsdfGeometry, options: TsdfOptions, log):
    if not options.uncertainty_weights:
        return None
    u = view.load_uncertainty(depth.shape, log)
    if u is None:
        return None
    s = options.uncertainty_scale * geom.trunc
    return (1.0 / (1.0 + (u / s) ** 2)).astype(np.float32)


def _count_visible(V: np.ndarray, views: Sequence[FusionView], geom: TsdfGeometry, options: TsdfOptions,
                   log=None) -> np.ndarray:
    """Per vertex, the number of views that see it (see module docstring).  Every view is tested: a floater
    lies in free space, away from the blocks near the surfaces a view observed."""
    count = np.zeros(len(V), np.int32)
    if len(V) == 0:
        return count
    X = np.asarray(V, np.float64)
    for view in views:
        depth = view.load_depth() if options.floater_occlusion else None
        h, w = depth.shape if depth is not None else (view.height, view.width)
        K = view.K_at(w, h)
        T = view.cam_from_world
        Xc = X @ T[:, :3].T + T[:, 3]
        z = Xc[:, 2]
        zs = np.where(z > 0, z, 1.0)
        u = np.floor(Xc[:, 0] / zs * K[0, 0] + K[0, 2]).astype(np.int64)
        v = np.floor(Xc[:, 1] / zs * K[1, 1] + K[1, 2]).astype(np.int64)
        ok = (z > 0) & (z <= geom.depth_max) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if depth is not None:
            d = np.zeros(len(V), np.float32)
            d[ok] = depth[v[ok], u[ok]]
            ok &= (d <= 0) | (z <= d + geom.trunc)
        count += ok
    return count


def _components_filter(V, F, min_triangles: int):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if min_triangles <= 0 or len(F) == 0:
        return np.ones(len(F), bool)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
    _, lab = connected_components(g, directed=False)
    tri_lab = lab[F[:, 0]]
    sizes = np.bincount(tri_lab)
    return sizes[tri_lab] >= min_triangles


def _drop_vertices(V, F, C, N, keep_v: np.ndarray, keep_f: np.ndarray | None = None):
    keep_f = (keep_v[F].all(1) if len(F) else np.zeros(0, bool)) if keep_f is None else keep_f & keep_v[F].all(1)
    F = F[keep_f]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    F = remap[F].astype(np.int32)
    return V[used], F, (C[used] if C is not None else None), (N[used] if N is not None else None)


def _merge_duplicates(V, F, C, N):
    if len(V) == 0:
        return V, F, C, N
    key = np.ascontiguousarray(V.astype(np.float32)).view(np.dtype((np.void, 12))).ravel()
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return V[first], inv[F].astype(np.int32), (C[first] if C is not None else None), (N[first] if N is not None else None)


# ------------------------------------------------------------------------------------------ driver
def fuse_tsdf(views: Sequence[FusionView], bounds: Bounds, options: TsdfOptions | None = None,
              log: Callable[[str], None] = print, progress: bool = True) -> FusedMesh:
    """Fuse the views' depth maps into a mesh in scene coordinates (see module docstring)."""
    from tqdm.auto import tqdm

    opt = options or TsdfOptions()
    opt.validate()
    if not views:
        raise SceneError("TSDF fusion: no views to fuse")
    t_start = time.perf_counter()
    device = resolve_device(opt.device)
    if opt.uncertainty_weights and device.get_type().name == "CUDA" and not _torch_cuda():
        # the weighted integration shares the grid's buffers with torch (dlpack): torch must see the GPU too
        if opt.device in (None, "auto"):
            import open3d.core as o3c

            device = o3c.Device("CPU:0")
        else:
            raise SceneError(f"fusion device {opt.device!r} with uncertainty_weights needs a CUDA build of torch "
                             f"(or set fusion.tsdf.uncertainty_weights=false)")
    geom = resolve_geometry(views, bounds, opt)
    log(f"[fusion] TSDF on {device}: voxel {geom.voxel_size:.4g}, truncation {geom.trunc:.4g}, "
        f"depth cut-off {geom.depth_max:.4g} (scene units), {len(views)} views")

    # pass 1: the blocks each view touches
    probe = _Grid(geom, opt, device, 16)
    all_keys = np.zeros(0, np.int64)
    boxes: list[tuple] = []
    for view in tqdm(views, desc="tsdf blocks", unit="view", disable=not progress, leave=False):
        depth = view.load_depth(log)
        h, w = depth.shape
        b = probe.frustum_blocks(depth, view.K_at(w, h), view.extrinsic4)
        if len(b):
            all_keys = np.union1d(all_keys, _keys(b))
            boxes.append((b.min(0), b.max(0)))
        else:
            boxes.append((None, None))
    del probe
    if len(all_keys) == 0:
        raise SceneError("TSDF fusion: no valid depth in any view")
    blocks = _unkeys(all_keys)
    per_chunk = opt.blocks_per_chunk()
    want = opt.max_blocks if opt.max_blocks is not None else None
    if want is not None and want > per_chunk:
        log(f"[fusion] max_blocks={want} is above what Open3D can mesh in one grid at block_resolution "
            f"{opt.block_resolution}: chunks of at most {per_chunk} blocks")
    chunks = plan_chunks(blocks, max(27, per_chunk))  # (a block and its 26 neighbours: the smallest chunk)
    t_plan = time.perf_counter() - t_start
    if len(chunks) > 1:
        log(f"[fusion] {len(blocks)} blocks exceed {per_chunk} per chunk: fusing {len(chunks)} spatial chunks")

    parts = []
    removed_floaters = 0
    n_views_integrated = 0
    for ci, (core, allowed_keys) in enumerate(chunks):
        single = len(chunks) == 1
        allowed = _unkeys(allowed_keys)
        lo, hi = allowed.min(0), allowed.max(0)
        grid = _Grid(geom, opt, device, len(allowed_keys) + 16, with_count=opt.uncertainty_weights)
        desc = "tsdf" if single else f"tsdf chunk {ci + 1}/{len(chunks)}"
        for i, view in enumerate(tqdm(views, desc=desc, unit="view", disable=not progress, leave=False)):
            blo, bhi = boxes[i]
            if blo is None or (bhi < lo).any() or (blo > hi).any():
                continue
            depth = view.load_depth()
            h, w = depth.shape
            K = view.K_at(w, h)
            b = grid.frustum_blocks(depth, K, view.extrinsic4)
            if not single:
                b = b[_isin_sorted(_keys(b), allowed_keys)]
            if len(b) == 0:
                continue
            color = view.load_color(w, h)
            weights = _pixel_weights(view, depth, geom, opt, log)
            grid.integrate(b, depth, color, K, view.extrinsic4, weights)
            n_views_integrated += 1
        V, F, C, N = grid.extract()
        if not single and len(F):
            cen = V[F].mean(1)
            cb = np.floor(cen / (geom.voxel_size * grid.res)).astype(np.int64)
            keep_f = _isin_sorted(_keys(cb), np.sort(_keys(core)))
        else:
            keep_f = np.ones(len(F), bool)
        if opt.floater_min_weight > 0 and len(V):
            wv = grid.vertex_weights(V, "count" if grid.with_count else "weight")
            vis = _count_visible(V, views, geom, opt)
            floater = (wv < opt.floater_min_weight) & (vis > opt.floater_min_views)
            removed_floaters += int(floater.sum())
            keep_v = ~floater
        else:
            keep_v = np.ones(len(V), bool)
        parts.append(_drop_vertices(V, F, C, N, keep_v, keep_f))
        del grid

    # merge chunks
    offs = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3), np.float32)
    F = np.concatenate([p[1] + o for p, o in zip(parts, offs)]) if parts else np.zeros((0, 3), np.int32)
    C = np.concatenate([p[2] for p in parts]) if parts and all(p[2] is not None for p in parts) else None
    N = np.concatenate([p[3] for p in parts]) if parts and all(p[3] is not None for p in parts) else None
    if len(chunks) > 1:
        V, F, C, N = _merge_duplicates(V, F, C, N)
    n_before_cc = len(F)
    if opt.min_component_triangles > 0:
        V, F, C, N = _drop_vertices(V, F, C, N, np.ones(len(V), bool), _components_filter(V, F, opt.min_component_triangles))
    stats = {
        "method": "tsdf", "device": str(device), "voxel_size": geom.voxel_size, "truncation": geom.trunc,
        "depth_max": geom.depth_max, "views": len(views), "blocks": int(len(blocks)), "chunks": len(chunks),
        "blocks_per_chunk": per_chunk, "volume_mb": len(blocks) * opt.block_resolution ** 3 * (BYTES_PER_VOXEL + 4 * opt.uncertainty_weights) / 2 ** 20,
        "floater_vertices_removed": removed_floaters, "small_component_triangles_removed": n_before_cc - len(F),
        "vertices": int(len(V)), "triangles": int(len(F)), "plan_seconds": t_plan,
        "seconds": time.perf_counter() - t_start, "options": asdict(opt),
    }
    if len(F) == 0:
        log("warning: TSDF fusion produced an empty mesh")
    log(f"[fusion] mesh: {len(V)} vertices, {len(F)} triangles ({removed_floaters} floater vertices removed) "
        f"in {stats['seconds']:.1f} s")
    return FusedMesh(V, F, C, N, stats).canonical()  # the same bytes for the same depth, run after run
