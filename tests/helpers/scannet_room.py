"""A synthetic room in both ScanNet evaluation layouts, scored with murre's ScanNet protocol and with the plain-numpy
legacy volume (:mod:`tests.helpers.legacy_tsdf`) in place of its re-fusion: the figures of docs/evaluation.md.

    python -m tests.helpers.scannet_room [--out DIR] [--scannet-module FILE.py]

The room (4 x 3 x 2.5 m, walls facing inwards) holds a table (1.2 x 0.8 x 0.45 m) and a low step
(0.6 x 0.6 x 0.12 m); 30 cameras at 0.5-1.6 m height look at the walls, the table top and the step, several at
grazing angles.  The prediction is the GT moved (walls 1-1.5 cm inwards, table 2 cm higher, step 1 cm smaller)
with 4 mm vertex noise.  Cases: Manhattan-SDF (640x480, voxel 0.04 m, fused in the normalised frame, scale 1/3),
the same room tilted (every pose and mesh rotated 20 deg about a skew axis), MonoSDF (1296x968, voxel 0.01 m).
``--scannet-module`` scores with another copy of ``murre/benchmarks/scannet.py`` (e.g. an older commit's).
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
from pathlib import Path

import numpy as np

from murre.evaluation.common import Geometry, save_geometry
from tests.helpers import legacy_tsdf
from tests.helpers.benchmarks import box_room, look_at

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.0, 2.5])
TABLE = (np.array([1.4, 1.1, 0.0]), np.array([2.6, 1.9, 0.45]))
STEP = (np.array([0.5, 0.4, 0.0]), np.array([1.1, 1.0, 0.12]))
K_MANHATTAN = np.array([[577.87, 0, 319.5], [0, 577.87, 239.5], [0, 0, 1.0]])
K_MONOSDF = np.array([[1170.19, 0, 647.75], [0, 1170.19, 483.75], [0, 0, 1.0]])


def _join(*gs: Geometry) -> Geometry:
    off = np.cumsum([0] + [len(g.vertices) for g in gs])
    return Geometry(np.concatenate([g.vertices for g in gs]), np.concatenate([g.faces + o for g, o in zip(gs, off)]))


def room(pred: bool = False, seed: int = 0) -> Geometry:
    """The GT room (walls facing inwards, furniture outwards), or the prediction: moved and noisy."""
    if not pred:
        return _join(box_room(LO, HI, 0.05), box_room(*TABLE, 0.05, inward=False), box_room(*STEP, 0.05, inward=False))
    g = _join(box_room(LO + [0.015, 0.01, 0.0], HI - [0.01, 0.015, 0.01], 0.05),
              box_room(TABLE[0] + [0, 0, 0.02], TABLE[1] + [0, 0, 0.02], 0.05, inward=False),
              box_room(STEP[0] + 0.01, STEP[1] - 0.01, 0.05, inward=False))
    rng = np.random.default_rng(seed)
    return Geometry(g.vertices + rng.normal(0, 0.004, g.vertices.shape), g.faces)


def poses() -> list[np.ndarray]:
    c = 0.5 * (LO + HI)
    out = []
    for i in range(30):
        a = 2 * np.pi * i / 30
        h = (0.5, 0.8, 1.2, 1.6, 0.62)[i % 5]
        eye = c + np.array([1.3 * np.cos(a), 1.0 * np.sin(a), h - c[2]])
        if i % 3 == 0:
            target = 0.5 * (TABLE[0] + TABLE[1]) + [0, 0, 0.2]  # the table top, at a low angle from low cameras
        elif i % 3 == 1:
            target = 0.5 * (STEP[0] + STEP[1]) + [0, 0, 0.1]
        else:
            target = eye + np.array([np.cos(a), np.sin(a), -0.15])  # a wall
        out.append(look_at(eye, target))
    return out


def _rotation(deg: float) -> np.ndarray:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx
    T[:3, 3] = [0.7, -0.4, 0.3]
    return T


def write_case(root: Path, preset: str, tilt: float = 0.0) -> dict:
    """The scene folder of one case; returns the paths and the frames the reference fuses."""
    import cv2

    T = _rotation(tilt) if tilt else np.eye(4)
    gt, pred = room().transformed(T), room(pred=True).transformed(T)
    c2ws = [T @ p for p in poses()]
    K4 = np.eye(4)
    d = root / preset
    if preset == "manhattan":
        K4[:3, :3] = K_MANHATTAN
        offset = T[:3, :3] @ (0.5 * (LO + HI)) + T[:3, 3]
        scale = 1.0 / 3.0
        (d / "pose").mkdir(parents=True, exist_ok=True)
        (d / "images").mkdir(parents=True, exist_ok=True)
        for i, p in enumerate(c2ws):
            pn = p.copy()
            pn[:3, 3] = (p[:3, 3] - offset) * scale
            np.savetxt(d / "pose" / f"{i * 10}.txt", pn, fmt="%.12f")
            cv2.imwrite(str(d / "images" / f"{i * 10}.png"), np.zeros((480, 640, 3), np.uint8))
        np.savetxt(d / "intrinsic.txt", K4, fmt="%.6f")
        (d / "scale.txt").write_text(f"{scale:.12f}\n")
        (d / "offset.txt").write_text(" ".join(f"{v:.12f}" for v in offset) + "\n")
        gt_path = save_geometry(d / "gt.obj", gt)
    else:
        K4[:3, :3] = K_MONOSDF
        (d / "pose").mkdir(parents=True, exist_ok=True)
        (d / "intrinsic").mkdir(parents=True, exist_ok=True)
        for i in range(10 * len(c2ws)):  # every 10th pose file is a test view
            np.savetxt(d / "pose" / f"{i}.txt", c2ws[i // 10], fmt="%.12f")
        np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K4, fmt="%.6f")
        gt_path = save_geometry(root / "GTmesh_lowres" / f"{preset}.obj", gt)
    pred_path = save_geometry(root / f"pred_{preset}.ply", pred)
    return {"scene_dir": d, "gt": gt_path, "pred": pred_path, "pred_geom": pred, "c2w": c2ws}


def reference_scores(case: dict, preset: str, scannet) -> dict:
    """The protocol with the legacy volume of tests/helpers/legacy_tsdf.py fusing the rendered depth."""
    from murre.evaluation.common import load_geometry

    P = scannet.PRESETS[preset]
    geom = load_geometry(case["pred"], merge_vertices=True)
    if preset == "manhattan":
        s = float((case["scene_dir"] / "scale.txt").read_text())
        o = np.array([float(t) for t in (case["scene_dir"] / "offset.txt").read_text().split()])
        to_norm = np.eye(4)
        to_norm[:3, :3] *= s
        to_norm[:3, 3] = -o * s
        geom = geom.transformed(to_norm)
        frames = [to_norm @ c for c in case["c2w"]]
        for F in frames:  # a c2w with a scaled rotation is not one: take the rotation back out
            F[:3, :3] /= s
        K, W, H, vox = K_MANHATTAN, 640, 480, P["voxel"] * s
    else:
        frames, K, W, H, vox = case["c2w"], K_MONOSDF, 1296, 968, P["voxel"]
    scene = scannet._scene(geom)
    fn = scannet._face_normals(geom)
    depth = [(scannet.render_depth(scene, K, c, W, H, cull_backfaces=True, geom=geom, pixel_offset=0.5, znear=0.05,
                                   zfar=100.0, face_normals=fn), c) for c in frames]
    V = legacy_tsdf.vertices(legacy_tsdf.integrate(depth, K, vox, P["trunc_factor"] * vox, P["depth_trunc"]))
    if preset == "manhattan":
        V = (V - to_norm[:3, 3]) / s
    gt = load_geometry(case["gt"], merge_vertices=preset == "monosdf")
    return scannet.scannet_prf(V, gt.vertices)


def _module(path: Path | None):
    if path is None:
        from murre.benchmarks import scannet

        return scannet
    spec = importlib.util.spec_from_file_location("scannet_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--scannet-module", type=Path, default=None)
    ap.add_argument("--no-reference", action="store_true", help="skip the (slow) numpy legacy volume")
    a = ap.parse_args(argv)
    mod = _module(a.scannet_module)
    tmp = tempfile.TemporaryDirectory() if a.out is None else None
    out = Path(tmp.name) if tmp else a.out
    print("| case | scorer | F@5cm | precision | recall | accuracy (m) | completeness (m) |")
    print("|---|---|---|---|---|---|---|")
    for label, preset, tilt in (("Manhattan, axis-aligned", "manhattan", 0.0), ("Manhattan, tilted", "manhattan", 20.0),
                                ("MonoSDF", "monosdf", 0.0)):
        case = write_case(out / label.replace(",", "").replace(" ", "_"), preset, tilt)
        m = mod.evaluate_scannet_scene(case["pred"], case["scene_dir"], case["gt"], preset=preset, mesh_space="world")
        rows = [("murre", m)]
        if not a.no_reference:
            rows.insert(0, ("legacy volume (numpy)", reference_scores(case, preset, mod)))
        for who, r in rows:
            print(f"| {label} | {who} | {r['fscore']:.5f} | {r['precision']:.5f} | {r['recall']:.5f} | "
                  f"{r['accuracy']:.6f} | {r['completeness']:.6f} |", flush=True)
    if tmp:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
