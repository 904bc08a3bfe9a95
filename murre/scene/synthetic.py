"""Deterministic synthetic scenes with ground truth (images, planar depth, cameras, mesh).

A scene is a triangle mesh (a closed box *room* with objects inside, or *objects* on a ground disk
under an empty sky) rendered by ray casting with Open3D's :class:`o3d.t.geometry.RaycastingScene`.

Output folder (see :func:`generate_scene`)::

    images/view_000.png ...   8-bit RGB
    depth/view_000.npy ...    float32 planar z-depth (camera z), 0 where no surface
    sparse_gt/0/              the GT cameras as a COLMAP model (poses, no points)
    sparse/0/                 the same model, only with ``write_known_cameras=True``
    gt_mesh.ply               the GT mesh (vertex colours = albedo at the vertices)
    cameras.json              K / cam_from_world per view, size, seed, config, scene parameters

Conventions are those of :mod:`murre.scene`: ``cam_from_world`` 3x4, OpenCV camera axes, K in COLMAP's
pixel convention (the centre of pixel (col i, row j) is at (i + 0.5, j + 0.5)).  The world is z-up:
the floor / ground plane is ``z = 0``.

Colour is a procedural *solid* texture (rotated multi-octave hash value noise plus blob layers,
evaluated at the 3D hit point, so it is consistent across views and not periodic), shaded by a fixed
directional light (view-independent Lambertian term).  Anti-aliasing: noise octaves finer than ~3
pixel footprints fade out (texture band limiting, so distant or grazing surfaces do not alias), and
pixels on geometric edges (silhouettes, creases) get ``supersample`` ** 2 colour rays.  Depth is cast
through pixel centres and refined in float64 against the hit triangle's plane.  Everything is
seeded: the same config gives byte-identical files.

Example::

    from murre.scene.synthetic import SyntheticSceneConfig, generate_scene
    scene = generate_scene("data/synth_room", SyntheticSceneConfig(seed=3, kind="room"))
    depth0 = scene.load_depth(scene.views[0].name)
"""
from __future__ import annotations

import colorsys
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.core.errors import ConfigError
from murre.core.memory import available_bytes
from murre.scene import KnownView, invert_pose, reconstruction_from_views, write_model

SCENE_KINDS = ("room", "object")
_OWN_OUTPUTS = ("images", "depth", "sparse_gt", "sparse/0", "gt_mesh.ply", "cameras.json")
_FORMAT = "murre-synthetic-v1"


@dataclass
class SyntheticSceneConfig:
    """Parameters of a synthetic scene; everything random is drawn from ``seed``."""

    seed: int = 0
    kind: str = "room"  # "room" | "object"
    num_views: int = 12
    width: int = 320
    height: int = 240
    fov_deg: float = 60.0  # horizontal field of view
    num_objects: int = 6  # fewer if they do not fit (cameras.json lists those placed)
    # texture resolution: finest noise cell (world units, metres; per object x U(0.85, 1.25)) and the
    # number of fbm octaves (each 2x coarser); blobs are 5 cells, speckles 2 cells
    texture_cell: float = 0.03
    texture_octaves: int = 5
    supersample: int = 2  # colour rays per axis for pixels on geometric edges
    # cameras
    arc_deg: float = 360.0  # angular span of the camera ring (views are spread evenly)
    elevation_deg: float = 45.0  # "object": camera elevation above the ground
    camera_jitter: float = 0.05  # relative jitter of camera positions / targets
    # room extent (x, y, z) in metres; None: drawn from the seed
    room_size: tuple[float, float, float] | None = None
    ground_radius: float = 4.0  # "object": radius of the ground disk (sky beyond: depth 0)
    light_dir: tuple[float, float, float] = (0.45, 0.3, 1.0)  # towards the light (world)
    ambient: float = 0.55
    write_known_cameras: bool = False  # also write the GT cameras as the scene's ``sparse/0``

    def validate(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise ValueError(f"kind must be one of {SCENE_KINDS}, got {self.kind!r}")
        if int(self.seed) < 0:
            raise ValueError("seed must be >= 0")
        if self.num_views < 1:
            raise ValueError("num_views must be >= 1")
        if self.width < 8 or self.height < 8:
            raise ValueError("width and height must be >= 8")
        if not 1.0 < self.fov_deg < 170.0:
            raise ValueError("fov_deg must be in (1, 170)")
        if self.num_objects < 0:
            raise ValueError("num_objects must be >= 0")
        if self.supersample < 1 or self.texture_octaves < 1 or self.texture_cell <= 0:
            raise ValueError("supersample and texture_octaves must be >= 1, texture_cell > 0")


@dataclass
class SyntheticScene:
    root: Path
    views: list[KnownView]
    config: SyntheticSceneConfig
    scene_info: dict = field(default_factory=dict)  # room box / ground / objects (see cameras.json)

    @property
    def image_dir(self) -> Path:
        return self.root / "images"

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    @property
    def gt_model_dir(self) -> Path:
        return self.root / "sparse_gt" / "0"

    @property
    def known_model_dir(self) -> Path | None:
        p = self.root / "sparse" / "0"
        return p if p.is_dir() else None

    @property
    def mesh_path(self) -> Path:
        return self.root / "gt_mesh.ply"

    @property
    def cameras_path(self) -> Path:
        return self.root / "cameras.json"

    def image_path(self, name: str) -> Path:
        return self.image_dir / name

    def depth_path(self, name: str) -> Path:
        return self.depth_dir / (Path(name).stem + ".npy")

    def load_depth(self, name: str) -> np.ndarray:
        return np.load(self.depth_path(name))


# ----------------------------------------------------------------------------------------------
# procedural solid texture
# ----------------------------------------------------------------------------------------------

_PX, _PY, _PZ = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F)


def _fmix32(h: np.ndarray) -> np.ndarray:
    h = h ^ (h >> np.uint32(16))
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h


def _value_noise(p: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Trilinear (quintic-faded) hash value noise in [0, 1] at points ``p`` (N,3), lattice period 1.

    ``seed`` is a uint32 scalar or (N,) array.  The hash has no short period (2**32 cells).
    """
    fl = np.floor(p)
    f = (p - fl).astype(np.float32)
    i = fl.astype(np.int64).astype(np.uint32)
    w = f * f * f * (f * (f * np.float32(6) - np.float32(15)) + np.float32(10))
    one = np.uint32(1)
    hx = (i[:, 0] * _PX, (i[:, 0] + one) * _PX)
    hy = (i[:, 1] * _PY, (i[:, 1] + one) * _PY)
    hz0, hz1 = (i[:, 2] * _PZ) ^ seed, ((i[:, 2] + one) * _PZ) ^ seed
    scale = np.float32(1.0 / 4294967296.0)
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    out = None
    for hz, wzc in ((hz0, np.float32(1) - wz), (hz1, wz)):
        plane = None
        for hyv, wyc in ((hy[0], np.float32(1) - wy), (hy[1], wy)):
            a = _fmix32(hx[0] ^ hyv ^ hz).astype(np.float32) * scale
            b = _fmix32(hx[1] ^ hyv ^ hz).astype(np.float32) * scale
            row = (a + (b - a) * wx) * wyc
            plane = row if plane is None else plane + row
        plane *= wzc
        out = plane if out is None else out + plane
    return out


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


@dataclass
class _Materials:
    """Per-object texture parameters (arrays indexed by object id)."""

    c0: np.ndarray  # (M,3) dark base colour
    c1: np.ndarray  # (M,3) light base colour
    c2: np.ndarray  # (M,3) blob colour
    c3: np.ndarray  # (M,3) speckle colour
    offset: np.ndarray  # (M,3) texture-space offset
    cell: np.ndarray  # (M,) finest cell size
    seed: np.ndarray  # (M,) uint32
    rotations: np.ndarray  # (octaves + 2, 3, 3) shared rotations, one per octave/layer


def _make_materials(rng: np.random.Generator, scales: Sequence[float], cfg: SyntheticSceneConfig) -> _Materials:
    n = len(scales)
    c0, c1, c2, c3 = [], [], [], []
    for _ in range(n):
        h = rng.uniform()
        c0.append(_hsv_to_rgb(h, rng.uniform(0.3, 0.8), rng.uniform(0.12, 0.3)))
        c1.append(_hsv_to_rgb(h + rng.uniform(-0.15, 0.15), rng.uniform(0.2, 0.6), rng.uniform(0.75, 0.95)))
        c2.append(_hsv_to_rgb(h + rng.uniform(0.3, 0.7), rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.95)))
        c3.append(_hsv_to_rgb(rng.uniform(), rng.uniform(0.0, 0.6), rng.choice([0.05, 0.97])))
    return _Materials(
        c0=np.array(c0), c1=np.array(c1), c2=np.array(c2), c3=np.array(c3),
        offset=rng.uniform(-1000, 1000, size=(n, 3)),
        cell=cfg.texture_cell * np.asarray(scales, np.float64) * rng.uniform(0.85, 1.25, size=n),
        seed=rng.integers(0, 2**32, size=n, dtype=np.uint64).astype(np.uint32),
        rotations=np.stack([_random_rotation(rng) for _ in range(cfg.texture_octaves + 2)]),
    )


# texture band limiting: an octave of cell c has weight clip(c / (_FADE * footprint) - 1, 0, 1)
_FADE = 1.5
_GAIN = 0.85  # fbm amplitude ratio between successive octaves
_BANDS = 20.0  # fbm -> colour mapping frequency (sin bands)
_ROOM_TEX, _GROUND_TEX = 1.0, 1.0  # texture scale of room surfaces / ground relative to objects
_RING = 4.2  # "object": camera distance from the scene centre


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _albedo(p: np.ndarray, obj: np.ndarray, footprint: np.ndarray | None, mat: _Materials,
            octaves: int) -> np.ndarray:
    """Albedo (N,3) float32 of solid texture at world points ``p`` (N,3) on objects ``obj`` (N,).

    ``footprint``: world size of a pixel there; octaves (and layers) with cells under ~3 footprints
    fade to their mean and are gone under 1.5 (band limiting).  None: no fading.
    """
    n = len(p)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    cell = mat.cell[obj]
    q = p + mat.offset[obj]
    seed = mat.seed[obj]

    def layer(k: int, c: np.ndarray, salt: int) -> np.ndarray:
        x = (q @ mat.rotations[k].T) / c[:, None]
        v = _value_noise(x, seed ^ np.uint32(salt))
        if footprint is not None:
            wgt = np.clip(c / (_FADE * footprint) - 1.0, 0.0, 1.0).astype(np.float32)
            v = np.float32(0.5) + (v - np.float32(0.5)) * wgt
        return v

    # fbm: octave 0 is the coarsest
    fbm = np.zeros(n, np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        c = cell * 2.0 ** (octaves - 1 - k)
        fbm += np.float32(amp) * (layer(k, c, 0x9E3779B9 + 977 * k) - np.float32(0.5))
        total += amp
        amp *= _GAIN
    # marble-like bands: full contrast everywhere (no flat clipped areas); fades to c0/c1 mid-grey
    # where all octaves are faded out (far away)
    t = (0.5 + 0.5 * np.sin(np.float32(_BANDS) * fbm / np.float32(total)))[:, None]
    col = mat.c0[obj] * (1 - t) + mat.c1[obj] * t
    # blobs (medium scale) and speckles (fine scale), soft edges
    blob = _smoothstep(0.62, 0.72, layer(octaves, cell * 5.0, 0x85EBCA6B))[:, None]
    col = col * (1 - blob) + mat.c2[obj] * blob
    speck = _smoothstep(0.70, 0.80, layer(octaves + 1, cell * 2.0, 0xC2B2AE35))[:, None]
    col = col * (1 - speck) + mat.c3[obj] * speck
    return col.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------

def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _legacy_vf(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.triangles, np.int64).copy()


def _make_object(kind: str, size: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """Object mesh resting on z = 0, centred on the z axis; returns (V, F, info) with footprint radius."""
    import open3d as o3d

    g = o3d.geometry.TriangleMesh
    if kind == "box":
        dims = size * rng.uniform(0.8, 1.8, size=3)
        V, F = _legacy_vf(g.create_box(*dims))
        V -= np.array([dims[0] / 2, dims[1] / 2, 0.0])
        radius = 0.5 * float(np.hypot(dims[0], dims[1]))
        params = {"dims": dims.tolist()}
    elif kind == "sphere":
        r = size * rng.uniform(0.6, 0.9)
        V, F = _legacy_vf(g.create_sphere(radius=r, resolution=24))
        V[:, 2] += r
        radius, params = r, {"radius": r}
    elif kind == "cylinder":
        r, h = size * rng.uniform(0.4, 0.7), size * rng.uniform(1.2, 2.6)
        V, F = _legacy_vf(g.create_cylinder(radius=r, height=h, resolution=32, split=1))
        V[:, 2] += h / 2
        radius, params = r, {"radius": r, "height": h}
    elif kind == "cone":
        r, h = size * rng.uniform(0.5, 0.8), size * rng.uniform(1.2, 2.2)
        V, F = _legacy_vf(g.create_cone(radius=r, height=h, resolution=32, split=1))
        radius, params = r, {"radius": r, "height": h}
    elif kind == "torus":
        R, r = size * rng.uniform(0.6, 0.8), size * rng.uniform(0.2, 0.3)
        V, F = _legacy_vf(g.create_torus(torus_radius=R, tube_radius=r, radial_resolution=40,
                                         tubular_resolution=16))
        V[:, 2] += r
        radius, params = R + r, {"torus_radius": R, "tube_radius": r}
    elif kind == "icosahedron":
        r = size * rng.uniform(0.6, 0.9)
        V, F = _legacy_vf(g.create_icosahedron(radius=r))
        V[:, 2] -= V[:, 2].min()
        radius, params = r, {"radius": r}
    else:  # pragma: no cover
        raise ValueError(kind)
    return V, F, {"type": kind, "footprint_radius": float(radius), **params}


_OBJECT_KINDS = ("box", "sphere", "cylinder", "cone", "torus", "icosahedron")


def _place_objects(rng: np.random.Generator, n: int, region_radius: float, size_range: tuple[float, float]):
    """Non-overlapping objects on z = 0 within a disk; returns lists of (V, F, info)."""
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    for k in range(n):
        kind = _OBJECT_KINDS[k % len(_OBJECT_KINDS)] if k < len(_OBJECT_KINDS) else str(rng.choice(_OBJECT_KINDS))
        for _attempt in range(200):
            size = rng.uniform(*size_range)
            V, F, info = _make_object(kind, size, rng)
            rad = info["footprint_radius"]
            if rad >= region_radius:
                continue
            rr = (region_radius - rad) * np.sqrt(rng.uniform())
            ang = rng.uniform(0, 2 * np.pi)
            c = np.array([rr * np.cos(ang), rr * np.sin(ang)])
            if all(np.linalg.norm(c - c2) > rad + r2 + 0.05 for c2, r2 in placed):
                break
        else:
            continue  # no room left for this object
        yaw = rng.uniform(0, 2 * np.pi)
        V = V @ _yaw(yaw).T + np.array([c[0], c[1], 0.0])
        placed.append((c, rad))
        info.update(center=[float(c[0]), float(c[1]), 0.0], yaw=float(yaw))
        out.append((V, F, info))
    return out, placed


def _room_mesh(lo: np.ndarray, hi: np.ndarray) -> tuple[list, list]:
    """Six separate wall/floor/ceiling quads of the box [lo, hi] (each its own texture object)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    quads = {
        "floor": [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)],
        "ceiling": [(x0, y0, z1), (x0, y1, z1), (x1, y1, z1), (x1, y0, z1)],
        "wall_y0": [(x0, y0, z0), (x0, y0, z1), (x1, y0, z1), (x1, y0, z0)],
        "wall_y1": [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)],
        "wall_x0": [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)],
        "wall_x1": [(x1, y0, z0), (x1, y0, z1), (x1, y1, z1), (x1, y1, z0)],
    }
    parts, infos = [], []
    for name, q in quads.items():
        parts.append((np.array(q, np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int64)))
        infos.append({"type": name, "texture_scale": _ROOM_TEX})
    return parts, infos


def _disk_mesh(radius: float, segments: int = 96) -> tuple[np.ndarray, np.ndarray]:
    a = np.arange(segments) * (2 * np.pi / segments)
    V = np.concatenate([[[0.0, 0.0, 0.0]], np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], 1)])
    i = np.arange(segments)
    F = np.stack([np.zeros_like(i), 1 + i, 1 + (i + 1) % segments], 1)
    return V, F.astype(np.int64)


def look_at(center: np.ndarray, target: np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world (3x4, OpenCV axes) of a camera at ``center`` looking at ``target``."""
    center = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ center)[:, None]], axis=1)


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """Pinhole K (COLMAP pixel convention) with the given horizontal FoV and square pixels."""
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


@dataclass
class _World:
    V: np.ndarray  # (nv,3) float64
    F: np.ndarray  # (nf,3) int64
    tri_obj: np.ndarray  # (nf,) object/material id
    vert_obj: np.ndarray  # (nv,)
    infos: list[dict]
    info: dict
    cams: list[np.ndarray]  # cam_from_world 3x4
    background: bool  # rays may miss (sky)


def _build_world(cfg: SyntheticSceneConfig, rng: np.random.Generator) -> _World:
    parts: list[tuple[np.ndarray, np.ndarray]] = []
    infos: list[dict] = []
    n = cfg.num_views
    jit = cfg.camera_jitter
    span = np.radians(cfg.arc_deg)
    step = span / n if cfg.arc_deg >= 359.999 else (span / max(n - 1, 1))
    phase = rng.uniform(0, 2 * np.pi)
    cams = []
    if cfg.kind == "room":
        if cfg.room_size is not None:
            size = np.asarray(cfg.room_size, np.float64)
        else:
            size = np.array([rng.uniform(5.5, 7.0), rng.uniform(4.5, 6.0), rng.uniform(2.6, 3.2)])
        lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
        hi = np.array([size[0] / 2, size[1] / 2, size[2]])
        rp, ri = _room_mesh(lo, hi)
        parts += rp
        infos += ri
        half = 0.5 * min(size[0], size[1])
        cam_r = max(half - 0.8, 0.5)
        objs, _ = _place_objects(rng, cfg.num_objects, max(cam_r - 0.5, 0.3), (0.2, 0.45))
        for V, F, info in objs:
            parts.append((V, F))
            infos.append(info)
        h_cam = min(1.55, 0.55 * size[2])
        for k in range(n):
            a = phase + k * step
            C = np.array([cam_r * np.cos(a), cam_r * np.sin(a), h_cam])
            C += rng.uniform(-1, 1, size=3) * jit * np.array([cam_r, cam_r, 2.0])
            target = np.array([0.0, 0.0, 0.8]) + rng.uniform(-1, 1, size=3) * jit * np.array([cam_r, cam_r, 2.0])
            cams.append(look_at(C, target))
        info = {"kind": "room", "room_min": lo.tolist(), "room_max": hi.tolist(), "ground_z": 0.0}
        background = False
    else:
        Vg, Fg = _disk_mesh(cfg.ground_radius)
        parts.append((Vg, Fg))
        infos.append({"type": "ground", "radius": cfg.ground_radius, "texture_scale": _GROUND_TEX})
        region = 1.4
        objs, _ = _place_objects(rng, cfg.num_objects, region, (0.25, 0.5))
        for V, F, info in objs:
            parts.append((V, F))
            infos.append(info)
        ring_r = _RING
        elev = np.radians(cfg.elevation_deg)
        for k in range(n):
            a = phase + k * step
            e = elev + rng.uniform(-1, 1) * jit * 0.5
            dist = ring_r * (1 + rng.uniform(-1, 1) * jit)
            C = dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            target = np.array([0.0, 0.0, 0.35]) + rng.uniform(-1, 1, size=3) * jit * np.array([2.0, 2.0, 1.0])
            cams.append(look_at(C, target))
        info = {"kind": "object", "ground_z": 0.0, "ground_radius": cfg.ground_radius,
                "object_region_radius": region}
        background = True
    Vs, Fs, tri_obj, vert_obj = [], [], [], []
    off = 0
    for i, (V, F) in enumerate(parts):
        Vs.append(V)
        Fs.append(F + off)
        tri_obj.append(np.full(len(F), i, np.int64))
        vert_obj.append(np.full(len(V), i, np.int64))
        off += len(V)
    info["objects"] = infos
    return _World(V=np.concatenate(Vs), F=np.concatenate(Fs), tri_obj=np.concatenate(tri_obj),
                  vert_obj=np.concatenate(vert_obj), infos=infos, info=info, cams=cams,
                  background=background)


# ----------------------------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------------------------

class _Caster:
    def __init__(self, V: np.ndarray, F: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        n = np.cross(b - a, c - a)
        area2 = np.linalg.norm(n, axis=1)
        self.normal = n / np.maximum(area2, 1e-300)[:, None]
        self.offset = np.einsum("ij,ij->i", self.normal, a)
        # the scene commits (builds its BVH) on the first query: do it now, before threads share it
        self.scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32) + np.float32([0, 0, 0, 0, 0, 1])))

    def cast(self, origin: np.ndarray, dirs: np.ndarray):
        """Cast rays (common origin, dirs (N,3) float64). Returns (t (N,) float64 with inf, prim (N,) int64 -1)."""
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        r = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        prim = r["primitive_ids"].numpy().astype(np.int64)
        hit = prim != np.int64(0xFFFFFFFF)
        prim[~hit] = -1
        t = np.full(len(dirs), np.inf)
        p = prim[hit]
        nrm = self.normal[p]
        denom = np.einsum("ij,ij->i", nrm, dirs[hit])
        t_ref = (self.offset[p] - nrm @ origin) / np.where(denom == 0, 1e-300, denom)
        t_emb = r["t_hit"].numpy()[hit].astype(np.float64)
        # the float64 plane intersection; fall back to Embree's t if it is not close (degenerate)
        ok = np.isfinite(t_ref) & (np.abs(t_ref - t_emb) <= 1e-3 * np.abs(t_emb) + 1e-6)
        t[hit] = np.where(ok, t_ref, t_emb)
        return t, prim


def _dirs_at(K: np.ndarray, R: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World ray directions (camera-z component 1) through continuous pixel coordinates (u, v)."""
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d_cam = np.stack([x, y, np.ones_like(x)], 1)
    return d_cam @ R  # rows: R^T d


def _shade(caster: _Caster, world: _World, mat: _Materials, cfg: SyntheticSceneConfig, f: float,
           C: np.ndarray, d: np.ndarray, t: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """Linear RGB (N,3) float32 of rays ``d`` from ``C`` with hits (t, prim); sky where prim < 0.

    The texture is band-limited to one *pixel*'s footprint (distance / f / sqrt|cos incidence|),
    whatever the sample density, so supersampled edge pixels and single-sample pixels match.
    """
    hit = prim >= 0
    rgb = np.empty((len(d), 3), np.float32)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    if (~hit).any():  # sky: smooth gradient by ray elevation (no features)
        el = np.clip(dn[~hit, 2], -1, 1)[:, None].astype(np.float32)
        rgb[~hit] = _SKY_LOW * (1 - el) + _SKY_HIGH * el
    p_idx = prim[hit]
    th = t[hit]
    P = C + th[:, None] * d[hit]
    n = caster.normal[p_idx]
    cosv = np.einsum("ij,ij->i", n, dn[hit])
    n = n * -np.sign(np.where(cosv == 0, 1.0, cosv))[:, None]  # face the viewer
    dist = th * np.linalg.norm(d[hit], axis=1)
    # footprint ellipse axes: dist/f and dist/f/|cos|; use their geometric mean (less over-blur at
    # grazing angles than the major axis, little aliasing)
    footprint = dist / f / np.sqrt(np.maximum(np.abs(cosv), 0.02))
    alb = _albedo(P, world.tri_obj[p_idx], footprint, mat, cfg.texture_octaves)
    L = np.asarray(cfg.light_dir, np.float64)
    L = L / np.linalg.norm(L)
    shade = cfg.ambient + (1 - cfg.ambient) * np.clip(n @ L, 0, None)
    rgb[hit] = alb * shade[:, None].astype(np.float32)
    return rgb


_SKY_LOW = np.array([0.78, 0.84, 0.92], np.float32)
_SKY_HIGH = np.array([0.45, 0.6, 0.85], np.float32)
_UP = np.array([0.0, 0.0, 1.0])


def _edge_mask(obj: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Pixels whose right/down neighbour shows another object, sky, or a face at > ~11 degrees."""
    H, W = obj.shape
    m = np.zeros((H, W), bool)
    dh = (obj[:, 1:] != obj[:, :-1]) | (np.einsum("ijk,ijk->ij", normal[:, 1:], normal[:, :-1]) < 0.98)
    dv = (obj[1:] != obj[:-1]) | (np.einsum("ijk,ijk->ij", normal[1:], normal[:-1]) < 0.98)
    m[:, 1:] |= dh
    m[:, :-1] |= dh
    m[1:] |= dv
    m[:-1] |= dv
    return m


def _render_view(caster: _Caster, world: _World, mat: _Materials, cfg: SyntheticSceneConfig,
                 K: np.ndarray, T: np.ndarray):
    """(RGB uint8 (H,W,3), planar depth float32 (H,W)) of one camera.

    Rays through pixel centres give the depth and the colour of interior pixels; pixels on geometric
    edges (object/sky boundaries, creases) get ``supersample`` x ``supersample`` colour rays.
    """
    W, H, s = cfg.width, cfg.height, cfg.supersample
    R, t = T[:, :3], T[:, 3]
    C = -R.T @ t
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    jj, ii = np.divmod(np.arange(H * W), W)
    d = _dirs_at(K, R, ii + 0.5, jj + 0.5)
    tc, prim = caster.cast(C, d)
    depth = np.where(np.isfinite(tc), tc, 0.0).reshape(H, W).astype(np.float32)  # dirs have z_cam = 1
    rgb = _shade(caster, world, mat, cfg, f, C, d, tc, prim)
    if s > 1:
        obj = np.where(prim >= 0, world.tri_obj[np.maximum(prim, 0)], -1).reshape(H, W)
        nrm = np.where((prim >= 0)[:, None], caster.normal[np.maximum(prim, 0)], _UP).reshape(H, W, 3)
        edge = np.flatnonzero(_edge_mask(obj, nrm))
        if len(edge):
            off = (np.arange(s) + 0.5) / s
            ou, ov = np.meshgrid(off, off)
            u = (ii[edge, None] + ou.ravel()[None]).ravel()
            v = (jj[edge, None] + ov.ravel()[None]).ravel()
            ds = _dirs_at(K, R, u, v)
            ts, ps = caster.cast(C, ds)
            rgb[edge] = _shade(caster, world, mat, cfg, f, C, ds, ts, ps).reshape(len(edge), s * s, 3).mean(axis=1)
    img8 = np.clip(rgb.reshape(H, W, 3) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img8, depth


# ----------------------------------------------------------------------------------------------
# scene folder
# ----------------------------------------------------------------------------------------------

def _prepare_out_dir(out: Path) -> None:
    if out.exists():
        if not out.is_dir():
            raise FileExistsError(f"{out}: exists and is not a folder")
        entries = list(out.iterdir())
        if entries and not (out / "cameras.json").is_file():
            raise FileExistsError(f"{out}: folder is not empty and is not a synthetic scene (no cameras.json)")
        for name in _OWN_OUTPUTS:  # a previous synthetic scene: replace only our own outputs
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        if (out / "sparse").is_dir() and not any((out / "sparse").iterdir()):
            (out / "sparse").rmdir()
    out.mkdir(parents=True, exist_ok=True)


def _write_mesh(path: Path, world: _World, mat: _Materials, cfg: SyntheticSceneConfig) -> None:
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(world.V)
    mesh.triangles = o3d.utility.Vector3iVector(world.F.astype(np.int32))
    col = _albedo(world.V, world.vert_obj, None, mat, cfg.texture_octaves)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(col, 0, 1).astype(np.float64))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False,
                                      write_vertex_normals=False, print_progress=False):
        raise OSError(f"{path}: cannot write mesh")


# What a scene costs, measured on this generator (peak RSS at 320x240 .. 1280x960, 1 .. 8 views, supersample 2): about
# 300 MB of meshes, Embree and libraries, up to ~500 bytes per pixel of working arrays in each rendering
# thread, and the rendered views held until they are written (RGB 3 + depth 4 bytes per pixel).  On disk
# a view is at most its raw RGB and its float32 depth (a PNG compresses the RGB).
_BASE_BYTES = 300 << 20
_RENDER_BYTES_PER_PIXEL = 500
_VIEW_BYTES_PER_PIXEL = 7
_RENDER_THREADS = 4


@dataclass(frozen=True)
class SceneFootprint:
    """Estimated peak memory and disk space (bytes) of :func:`generate_scene` for a config."""

    memory: int
    disk: int


def scene_footprint(cfg: SyntheticSceneConfig) -> SceneFootprint:
    """The memory and disk :func:`generate_scene` needs for ``cfg`` (estimates from the constants above)."""
    pixels = int(cfg.width) * int(cfg.height)
    views = int(cfg.num_views)
    threads = max(1, min(os.cpu_count() or 1, _RENDER_THREADS, views))
    memory = _BASE_BYTES + threads * pixels * _RENDER_BYTES_PER_PIXEL + views * pixels * _VIEW_BYTES_PER_PIXEL
    return SceneFootprint(memory=memory, disk=views * (pixels * _VIEW_BYTES_PER_PIXEL + 4096))


def _free_disk(path: Path) -> int:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return 1 << 62  # unknown: the write itself reports a full disk


def _gb(n: int) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9)):
        if n >= scale / 10:
            return f"{n / scale:,.1f} {unit}"
    return f"{n / 1e6:,.1f} MB"


def check_scene_fits(cfg: SyntheticSceneConfig, out_dir: Path | str, what: str | None = None) -> SceneFootprint:
    """Refuse (:class:`ConfigError`, one line starting with ``what``, default the config's size fields) a
    scene whose estimated memory or disk (:func:`scene_footprint`) exceeds what is available."""
    fp = scene_footprint(cfg)
    what = what or f"num_views={cfg.num_views}, width={cfg.width}, height={cfg.height}"
    mem, disk = available_bytes(), _free_disk(Path(out_dir))
    if fp.memory > mem:
        raise ConfigError(f"{what}: the scene needs about {_gb(fp.memory)} of memory to render, {_gb(mem)} is "
                          f"available; use fewer or smaller views")
    if fp.disk > disk:
        raise ConfigError(f"{what}: the scene needs about {_gb(fp.disk)} of disk in {out_dir}, {_gb(disk)} is "
                          f"free; use fewer or smaller views")
    return fp


def generate_scene(out_dir: Path | str, config: SyntheticSceneConfig | None = None) -> SyntheticScene:
    """Render a synthetic scene into ``out_dir`` (created; a previous synthetic scene there is replaced).

    Raises FileExistsError if ``out_dir`` holds anything but a previous synthetic scene.
    """
    import cv2

    cfg = config or SyntheticSceneConfig()
    cfg.validate()
    out = Path(out_dir)
    check_scene_fits(cfg, out)  # before the camera ring and the render buffers are allocated
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x6D757272]))
    world = _build_world(cfg, rng)
    mat = _make_materials(rng, [i.get("texture_scale", 1.0) for i in world.infos], cfg)
    K = intrinsics(cfg.width, cfg.height, cfg.fov_deg)
    caster = _Caster(world.V, world.F)

    # views are independent; numpy and Embree release the GIL, so threads use the cores
    with ThreadPoolExecutor(max_workers=max(1, min(os.cpu_count() or 1, 4, len(world.cams)))) as ex:
        rendered = list(ex.map(lambda T: _render_view(caster, world, mat, cfg, K, T), world.cams))

    _prepare_out_dir(out)
    (out / "images").mkdir()
    (out / "depth").mkdir()
    views: list[KnownView] = []
    for k, (T, (img, depth)) in enumerate(zip(world.cams, rendered)):
        name = f"view_{k:03d}.png"
        valid = depth > 0
        if not world.background and not valid.all():
            raise RuntimeError(f"{name}: rays escaped the room (camera outside?)")
        if not valid.any():
            raise RuntimeError(f"{name}: camera sees no surface")
        if not cv2.imwrite(str(out / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{out / 'images' / name}: cannot write image")
        np.save(out / "depth" / f"view_{k:03d}.npy", depth)
        views.append(KnownView(name=name, width=cfg.width, height=cfg.height, K=K.copy(), cam_from_world=T.copy()))

    rec = reconstruction_from_views(views)
    write_model(rec, out / "sparse_gt" / "0")
    if cfg.write_known_cameras:
        write_model(rec, out / "sparse" / "0")
    _write_mesh(out / "gt_mesh.ply", world, mat, cfg)

    doc = {
        "format": _FORMAT,
        "seed": int(cfg.seed),
        "width": int(cfg.width),
        "height": int(cfg.height),
        "config": _jsonable(asdict(cfg)),
        "scene": _jsonable(world.info),
        "views": [
            {"name": v.name, "depth": f"depth/{Path(v.name).stem}.npy", "K": v.K.tolist(),
             "cam_from_world": v.cam_from_world.tolist(),
             "center": invert_pose(v.cam_from_world)[:, 3].tolist()}
            for v in views
        ],
    }
    (out / "cameras.json").write_text(json.dumps(doc, indent=1) + "\n")
    return SyntheticScene(root=out, views=views, config=cfg, scene_info=doc["scene"])


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


def load_synthetic_scene(root: Path | str) -> SyntheticScene:
    """Open a folder written by :func:`generate_scene` (views and config from ``cameras.json``)."""
    root = Path(root)
    doc = json.loads((root / "cameras.json").read_text())
    if doc.get("format") != _FORMAT:
        raise ValueError(f"{root / 'cameras.json'}: not a murre synthetic scene")
    c = dict(doc["config"])
    if c.get("room_size") is not None:
        c["room_size"] = tuple(c["room_size"])
    c["light_dir"] = tuple(c["light_dir"])
    cfg = SyntheticSceneConfig(**c)
    views = [KnownView(name=v["name"], width=doc["width"], height=doc["height"], K=np.array(v["K"]),
                       cam_from_world=np.array(v["cam_from_world"])) for v in doc["views"]]
    return SyntheticScene(root=root, views=views, config=cfg, scene_info=doc["scene"])
