"""A plain-numpy TSDF volume with the conventions of Open3D 0.18's legacy ``ScalableTSDFVolume`` (the volume
the ScanNet references fuse with), written from its source, to test murre's stand-in against.

What it does, with the lines of Open3D v0.18.0 (cpp/open3d/...) each rule comes from:

* voxel grid: global voxel index ``g`` (unit index * 16 + index in the unit) has its centre at
  ``(g + 1/2) * voxel`` in the volume's frame: units are UniformTSDFVolumes with origin ``unit * 16 * voxel``
  (pipelines/integration/ScalableTSDFVolume.cpp:364-370) whose voxel ``x`` sits at
  ``half_voxel_length + voxel_length * x + origin`` (UniformTSDFVolume.cpp:395-402);
* touched units per depth map: every 4th pixel (rows and columns 0, 4, ...) with depth > 0 back-projected at
  its integer pixel index, ``x = (j - cx) z / fx`` (geometry/PointCloudFactory.cpp:53-61), and every unit
  meeting the cube ``point +- sdf_trunc``, unit index ``floor(x / unit_length)``
  (ScalableTSDFVolume.cpp:72-96, ScalableTSDFVolume.h:83-86); a touched unit is integrated whole;
* a voxel's pixel: ``u_f = x fx / z + cx + 0.5``, kept when ``0.0001 <= u_f < width - 0.0001`` (and v), pixel
  ``int(u_f)`` (UniformTSDFVolume.cpp:385-386, 413-421); skipped when z <= 0 or the depth there is <= 0;
* SDF ``(d - z) * sqrt(1 + ((u - cx)/fx)^2 + ((v - cy)/fy)^2)`` at the integer pixel (the distance along the
  ray: UniformTSDFVolume.cpp:428-431, geometry/ImageFactory.cpp:14-42); integrated when ``sdf > -sdf_trunc``
  as ``min(1, sdf / sdf_trunc)``, running mean with unit weights (UniformTSDFVolume.cpp:432-440, 456);
* marching cubes: a cube (8 voxels) only when all 8 have weight != 0; a vertex on each of its edges whose two
  voxels differ in ``tsdf < 0``, at ``(g + 1/2) * voxel`` plus ``|f0| / (|f0| + |f1|) * voxel`` along the edge,
  one vertex per edge however many cubes share it (ScalableTSDFVolume.cpp:203-350).

``along_ray=False`` uses the z difference ``d - z`` instead (the tensor VoxelBlockGrid's SDF), everything else
as above: the stand-in must then agree to numerical noise.  ``box=(lo, hi)`` (global voxel indices,
inclusive lo, exclusive hi) integrates every voxel of that box in every frame instead of the touched units:
Open3D's UniformTSDFVolume with ``origin = lo * voxel``, ``resolution = hi - lo``.

Everything is in float64 (Open3D computes the voxel's camera coordinates in float32): a voxel whose projection
falls within ~1e-5 px of a pixel border may read the neighbouring pixel; that is the noise the tests allow.

``python -m tests.helpers.legacy_tsdf`` scores a synthetic room (a low box, a table, walls; both ScanNet
protocols) with murre's ScanNet evaluation and with this volume in its place (docs/evaluation.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

UNIT = 16
STRIDE = 4


@dataclass
class LegacyVolume:
    tsdf: np.ndarray  # (X, Y, Z) float64
    weight: np.ndarray  # (X, Y, Z) float64
    lo: np.ndarray  # global voxel index of tsdf[0, 0, 0]
    voxel: float


def touched_units(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, voxel: float, sdf_trunc: float) -> np.ndarray:
    """The units ScalableTSDFVolume::Integrate opens for one depth map, (N, 3) unit indices."""
    H, W = depth.shape
    out = set()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    L = UNIT * voxel
    for i in range(0, H, STRIDE):
        js = np.arange(0, W, STRIDE)
        z = depth[i, js].astype(np.float64)
        ok = z > 0
        js, z = js[ok], z[ok]
        if len(z) == 0:
            continue
        pc = np.stack([(js - cx) * z / fx, (i - cy) * z / fy, z], 1)
        p = pc @ c2w[:3, :3].T + c2w[:3, 3]
        a = np.floor((p - sdf_trunc) / L).astype(int)
        b = np.floor((p + sdf_trunc) / L).astype(int)
        for lo, hi in zip(a, b):
            for x in range(lo[0], hi[0] + 1):
                for y in range(lo[1], hi[1] + 1):
                    for zz in range(lo[2], hi[2] + 1):
                        out.add((x, y, zz))
    return np.array(sorted(out), int).reshape(-1, 3)


def integrate(frames: Iterable[tuple[np.ndarray, np.ndarray]], K: np.ndarray, voxel: float, sdf_trunc: float,
              depth_trunc: float, along_ray: bool = True, box: tuple | None = None) -> LegacyVolume:
    """Fuse ``(z-depth, c2w)`` frames; depth beyond ``depth_trunc`` is no depth (create_from_color_and_depth)."""
    K = np.asarray(K, np.float64)
    frames = [(np.where(np.asarray(d, np.float64) > depth_trunc, 0.0, np.asarray(d, np.float64)),
               np.asarray(T, np.float64)) for d, T in frames]
    if box is None:
        per_frame = [touched_units(d, K, T, voxel, sdf_trunc) for d, T in frames]
        allu = np.concatenate([u for u in per_frame if len(u)])
        lo, hi = allu.min(0) * UNIT, (allu.max(0) + 1) * UNIT
    else:
        lo, hi = np.asarray(box[0], int), np.asarray(box[1], int)
        per_frame = [None] * len(frames)
    shape = tuple(hi - lo)
    tsdf, weight = np.zeros(shape), np.zeros(shape)
    off = np.stack(np.meshgrid(np.arange(UNIT), np.arange(UNIT), np.arange(UNIT), indexing="ij"), -1).reshape(-1, 3)
    for (d, T), units in zip(frames, per_frame):
        if units is None:
            g = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
            _integrate_voxels(tsdf, weight, lo, g, d, T, K, voxel, sdf_trunc, along_ray)
        else:
            for c0 in range(0, len(units), 512):  # (memory)
                g = (units[c0:c0 + 512, None, :] * UNIT + off[None]).reshape(-1, 3)
                _integrate_voxels(tsdf, weight, lo, g, d, T, K, voxel, sdf_trunc, along_ray)
    return LegacyVolume(tsdf, weight, lo, float(voxel))


def _integrate_voxels(tsdf, weight, lo, g, d, T, K, voxel, sdf_trunc, along_ray) -> None:
    """One depth map into the voxels of global indices ``g`` (each at most once)."""
    H, W = d.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    X = (g + 0.5) * voxel
    w2c = np.linalg.inv(T)
    pc = X @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uf = pc[:, 0] * fx / z + cx + 0.5
        vf = pc[:, 1] * fy / z + cy + 0.5
    ok = (z > 0) & (uf >= 0.0001) & (uf < W - 0.0001) & (vf >= 0.0001) & (vf < H - 0.0001)
    g, z, u, v = g[ok], z[ok], uf[ok].astype(int), vf[ok].astype(int)
    dd = d[v, u]
    ok = dd > 0
    g, z, u, v, dd = g[ok], z[ok], u[ok], v[ok], dd[ok]
    sdf = dd - z
    if along_ray:
        sdf = sdf * np.sqrt(((u - cx) / fx) ** 2 + ((v - cy) / fy) ** 2 + 1.0)
    ok = sdf > -sdf_trunc
    idx = tuple((g[ok] - lo).T)
    t = np.minimum(1.0, sdf[ok] / sdf_trunc)
    w = weight[idx]
    tsdf[idx] = (tsdf[idx] * w + t) / (w + 1.0)
    weight[idx] = w + 1.0


def vertices(vol: LegacyVolume) -> np.ndarray:
    """The marching-cubes vertices of the volume (one per edge with a sign change in a complete cube)."""
    f, obs = vol.tsdf, vol.weight != 0
    X, Y, Z = f.shape
    cube = np.ones((X - 1, Y - 1, Z - 1), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                cube &= obs[dx:X - 1 + dx, dy:Y - 1 + dy, dz:Z - 1 + dz]
    out = []
    neg = f < 0
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        edge = obs[tuple(a)] & obs[tuple(b)] & (neg[tuple(a)] != neg[tuple(b)])  # edge from g to g + e_axis
        # the edge belongs to the cubes with lower corner g - (0 or 1) along the two other axes
        pad = np.zeros(tuple(n + 2 for n in cube.shape), bool)
        pad[1:-1, 1:-1, 1:-1] = cube  # pad[g + 1] = cube[g]; no cube outside
        others = [k for k in range(3) if k != axis]
        inc = np.zeros(edge.shape, bool)
        for s0 in (0, 1):
            for s1 in (0, 1):
                sl = [None] * 3
                shift = {others[0]: s0, others[1]: s1, axis: 0}
                for k in range(3):
                    n = edge.shape[k]
                    sl[k] = slice(1 - shift[k], 1 - shift[k] + n)
                inc |= pad[tuple(sl)]
        edge &= inc
        g = np.argwhere(edge)
        f0 = np.abs(f[tuple(g.T)])
        g1 = g.copy()
        g1[:, axis] += 1
        f1 = np.abs(f[tuple(g1.T)])
        p = (g + vol.lo + 0.5) * vol.voxel
        p[:, axis] += f0 * vol.voxel / (f0 + f1)
        out.append(p)
    return np.concatenate(out)
