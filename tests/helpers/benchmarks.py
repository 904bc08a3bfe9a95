"""Tiny synthetic benchmark folders written in the exact dataset formats (tests, demos of the harness).

Each writer returns a dict with the paths it wrote and the known geometry, so a caller can write
predictions with a known error and check the score.  Sizes are small (a few MB at most) and every
random choice is seeded.

* :func:`write_dtu_fixture` -- MonoSDF DTU ``scan{N}/`` (cameras.npz, image/, mask/) + the official GT
  (``ObsMask/ObsMask{N}_10.mat``, ``ObsMask/Plane{N}.mat`` via scipy, ``Points/stl/stl{NNN}_total.ply``).
* :func:`write_replica_fixture` -- MonoSDF Replica ``scan{k}/`` (cameras.npz, traj.txt, *_rgb.png) +
  ``cull_GTmesh/{name}.ply``.
* :func:`write_scannet_fixture` -- Manhattan-SDF ``{scene}/`` (images/, pose/, intrinsic.txt, gt.obj,
  scale.txt, offset.txt) or the MonoSDF variant (scan{k}/cameras.npz, pose/, intrinsic/, GTmesh_lowres/).
* :func:`write_waymo_fixture` -- NOTR ``{idx:03d}/`` (images/, ego_pose/, extrinsics/, intrinsics/, lidar/*.bin).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from murre.evaluation.common import Geometry, save_geometry

__all__ = ["grid_plane", "box_room", "look_at", "write_dtu_fixture", "write_replica_fixture",
           "write_scannet_fixture", "write_waymo_fixture", "write_texture_image"]


def grid_plane(x0, x1, y0, y1, step, z=0.0) -> Geometry:
    """A triangulated grid on the plane z = const (vertices exactly on the grid)."""
    xs = np.arange(x0, x1 + step * 0.5, step)
    ys = np.arange(y0, y1 + step * 0.5, step)
    X, Y = np.meshgrid(xs, ys)
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, float(z))], 1)
    nx = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])
    return Geometry(V, F.astype(np.int64))


def box_room(lo, hi, step: float, inward: bool = True) -> Geometry:
    """The six inner faces of an axis-aligned box, each a grid with about ``step`` spacing; triangles
    wound so their normals point into the room (towards cameras inside) when ``inward``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    Vs, Fs, off = [], [], 0
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        nu = max(1, int(round((hi[u] - lo[u]) / step)))
        nv = max(1, int(round((hi[v] - lo[v]) / step)))
        us, vs = np.linspace(lo[u], hi[u], nu + 1), np.linspace(lo[v], hi[v], nv + 1)
        U, W = np.meshgrid(us, vs, indexing="ij")
        for side, val in ((0, lo[axis]), (1, hi[axis])):
            V = np.zeros((U.size, 3))
            V[:, u], V[:, v], V[:, axis] = U.ravel(), W.ravel(), val
            i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
            a = (i * (nv + 1) + j).ravel()
            t1 = np.stack([a, a + nv + 1, a + nv + 2], 1)
            t2 = np.stack([a, a + nv + 2, a + 1], 1)
            F = np.concatenate([t1, t2])
            # orientation: normal of (e_u x e_v) is +axis for the cyclic order (u, v, axis)
            n_sign = 1.0 if (u, v, axis) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
            want = 1.0 if side == 0 else -1.0  # into the room
            if not inward:
                want = -want
            if n_sign != want:
                F = F[:, [0, 2, 1]]
            Vs.append(V)
            Fs.append(F + off)
            off += len(V)
    return Geometry(np.concatenate(Vs), np.concatenate(Fs).astype(np.int64))


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """4x4 camera-to-world, OpenCV axes (x right, y down, z forward)."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    if abs(np.dot(z, up / np.linalg.norm(up))) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def write_texture_image(path: Path, width: int, height: int, seed: int = 0) -> Path:
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (max(2, height // 8), max(2, width // 8), 3), dtype=np.uint8)
    img = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


def plane_texture(extent: float, cells: int = 160, seed: int = 0, size: int = 1024) -> np.ndarray:
    """(size, size, 3) uint8 texture of the square [-extent, extent]^2: smooth multi-scale noise."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for k, w in ((cells // 4, 0.5), (cells, 0.35), (cells * 2, 0.15)):
        small = rng.random((k, k, 3)).astype(np.float32)
        img += w * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def render_textured_plane(texture: np.ndarray, extent: float, K: np.ndarray, c2w: np.ndarray, width: int,
                          height: int) -> np.ndarray:
    """(H, W, 3) uint8 image of the plane z = 0 carrying ``texture`` on [-extent, extent]^2 (integer
    pixel centres, OpenCV camera), so every view sees the same surface colours (SfM can match them)."""
    import cv2

    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[..., 2]
    x, y = o[0] + t * d[..., 0], o[1] + t * d[..., 1]
    n = texture.shape[0]
    mx = ((x + extent) / (2 * extent) * (n - 1)).astype(np.float32)
    my = ((y + extent) / (2 * extent) * (n - 1)).astype(np.float32)
    img = cv2.remap(texture, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    img[~(t > 0)] = 0
    return img


def _world_mat(K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    w2c = np.linalg.inv(c2w)
    P = np.eye(4)
    P[:3, :4] = K @ w2c[:3, :4]
    return P


# ----------------------------------------------------------------------------------------------------


def write_dtu_fixture(root: Path | str, scan: int = 24, n_views: int = 8, size=(480, 360), focal: float = 1200.0,
                      distance: float = 300.0, half: float = 10.0, gt_step: float = 0.25, scale: float = 50.0,
                      write_images: bool = True) -> dict:
    """A 20 x 20 mm square patch (z = 0, mm) seen by ``n_views`` cameras ``distance`` mm away.

    ``root/scan{N}/{cameras.npz, image/, mask/}`` and ``root/Offical_DTU_Dataset/{ObsMask, Points/stl}``.
    scale_mat = diag(scale, scale, scale, 1): normalised = world / scale.
    """
    import cv2
    import scipy.io

    root = Path(root)
    scan_dir = root / f"scan{scan}"
    gt_dir = root / "Offical_DTU_Dataset"
    W, H = size
    K = np.array([[focal, 0, (W - 1) / 2], [0, focal, (H - 1) / 2], [0, 0, 1.0]])
    S = np.diag([scale, scale, scale, 1.0])
    cams = {}
    corners = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], np.float64)
    (scan_dir / "mask").mkdir(parents=True, exist_ok=True)
    (scan_dir / "image").mkdir(parents=True, exist_ok=True)
    c2ws = []
    texture = plane_texture(60.0, seed=scan) if write_images else None
    for i in range(n_views):
        az = 2 * np.pi * i / n_views
        el = np.deg2rad(60.0 + 10.0 * (i % 2))
        eye = distance * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        c2w = look_at(eye, (0, 0, 0))
        c2ws.append(c2w)
        cams[f"world_mat_{i}"] = _world_mat(K, c2w)
        cams[f"scale_mat_{i}"] = S
        w2c = np.linalg.inv(c2w)
        pc = corners @ w2c[:3, :3].T + w2c[:3, 3]
        uv = (pc[:, :2] / pc[:, 2:]) * focal + K[:2, 2]
        mask = np.zeros((H, W, 3), np.uint8)
        cv2.fillConvexPoly(mask, np.rint(uv).astype(np.int32), (255, 255, 255))
        cv2.imwrite(str(scan_dir / "mask" / f"{i:03d}.png"), mask)
        if write_images:  # the textured plane (object + background), consistent across views
            cv2.imwrite(str(scan_dir / "image" / f"{i:06d}.png"),
                        render_textured_plane(texture, 60.0, K, c2w, W, H)[..., ::-1])
    np.savez(scan_dir / "cameras.npz", **cams)

    # official GT
    (gt_dir / "ObsMask").mkdir(parents=True, exist_ok=True)
    bb = np.array([[-25.0, -25.0, -5.0], [25.0, 25.0, 5.0]])
    res = 1.0
    shape = tuple(int(v) for v in np.rint((bb[1] - bb[0]) / res).astype(int) + 1)
    scipy.io.savemat(str(gt_dir / "ObsMask" / f"ObsMask{scan}_10.mat"),
                     {"ObsMask": np.ones(shape, np.uint8), "BB": bb, "Res": np.array([[res]])})
    scipy.io.savemat(str(gt_dir / "ObsMask" / f"Plane{scan}.mat"), {"P": np.array([[0.0], [0.0], [1.0], [5.0]])})
    gt = grid_plane(-half, half, -half, half, gt_step).vertices
    save_geometry(gt_dir / "Points" / "stl" / f"stl{scan:03d}_total.ply", Geometry(gt, None))
    return {"scan_dir": scan_dir, "gt_root": gt_dir, "scale_mat": S, "half": half, "K": K, "c2w": c2ws,
            "size": (W, H), "gt_points": gt}


REPLICA_LO, REPLICA_HI = (0.0, 0.0, 0.0), (4.0, 3.0, 2.5)


def _room_poses(lo, hi, radius: float = 0.0, n_ring: int = 6) -> list[np.ndarray]:
    c = 0.5 * (np.asarray(lo) + np.asarray(hi))
    poses = []
    for el in (0.0, 45.0, -45.0):
        for i in range(n_ring):
            a = 2 * np.pi * i / n_ring
            e = np.deg2rad(el)
            eye = c + radius * np.array([np.cos(a), np.sin(a), 0.0])
            poses.append(look_at(eye, eye + np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])))
    poses.append(look_at(c, c + np.array([0.01, 0.0, 1.0])))   # up
    poses.append(look_at(c, c + np.array([0.01, 0.0, -1.0])))  # down
    return poses


def write_replica_fixture(root: Path | str, scan: str = "scan2", gt_name: str = "room1", step: float = 0.1,
                          write_images: bool = True) -> dict:
    """A 4 x 3 x 2.5 m box room (inner faces); cameras at the centre looking at every wall."""
    from murre.benchmarks.replica import REPLICA_CAMERA

    root = Path(root)
    d = root / scan
    d.mkdir(parents=True, exist_ok=True)
    W, H, fx, fy, cx, cy = REPLICA_CAMERA
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    poses = _room_poses(REPLICA_LO, REPLICA_HI)
    np.savetxt(d / "traj.txt", np.stack([p.ravel() for p in poses]), fmt="%.9f")
    c = 0.5 * (np.array(REPLICA_LO) + np.array(REPLICA_HI))
    S = np.eye(4)
    S[:3, :3] *= 3.0
    S[:3, 3] = c
    np.savez(d / "cameras.npz", **{f"world_mat_{i}": _world_mat(K, p) for i, p in enumerate(poses)},
             **{f"scale_mat_{i}": S for i in range(len(poses))})
    if write_images:
        for i in range(len(poses)):
            write_texture_image(d / f"{i:06d}_rgb.png", 384, 384, seed=i)
    gt = box_room(REPLICA_LO, REPLICA_HI, step)
    gt_path = save_geometry(root / "cull_GTmesh" / f"{gt_name}.ply", gt)
    return {"scan_dir": d, "gt_path": gt_path, "scale_mat": S, "poses": poses, "lo": REPLICA_LO, "hi": REPLICA_HI}


def write_scannet_fixture(root: Path | str, scene: str = "0050_00", preset: str = "manhattan", size=(80, 60),
                          step: float = 0.05, n_pose_files: int | None = None, write_images: bool = True) -> dict:
    """A 4 x 3 x 2.5 m box room; 38 views (12 directions x 3 elevations around a 1 m circle, up, down).

    ``manhattan``: ``root/{scene}/`` with normalised poses (offset = camera-AABB centre, scale =
    1/(1.1 max |t - offset|)), scale.txt/offset.txt, gt.obj (world).  ``monosdf``: ``root/scan1/`` with
    cameras.npz, ``pose/{i}.txt`` (world c2w, ``n_pose_files`` files of which every 10th is a view),
    ``intrinsic/intrinsic_color.txt`` and ``root/GTmesh_lowres/{scene}.obj``.
    """
    root = Path(root)
    lo, hi = (0.0, 0.0, 0.0), (4.0, 3.0, 2.5)
    W, H = size
    f = W / 2.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    poses = _room_poses(lo, hi, radius=1.0, n_ring=12)
    gt = box_room(lo, hi, step)
    K4 = np.eye(4)
    K4[:3, :3] = K
    if preset == "manhattan":
        d = root / scene
        (d / "pose").mkdir(parents=True, exist_ok=True)
        t = np.stack([p[:3, 3] for p in poses])
        offset = 0.5 * (t.min(0) + t.max(0))
        scale = 1.0 / (1.1 * np.linalg.norm(t - offset, axis=1).max())
        for i, p in enumerate(poses):
            fid = i * 10
            pn = p.copy()
            pn[:3, 3] = (p[:3, 3] - offset) * scale
            np.savetxt(d / "pose" / f"{fid}.txt", pn, fmt="%.9f")
            if write_images:
                write_texture_image(d / "images" / f"{fid}.png", W, H, seed=i)
            else:
                import cv2

                (d / "images").mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(d / "images" / f"{fid}.png"), np.zeros((H, W, 3), np.uint8))
        np.savetxt(d / "intrinsic.txt", K4, fmt="%.6f")
        (d / "scale.txt").write_text(f"{scale:.9f}\n")
        (d / "offset.txt").write_text(" ".join(f"{v:.9f}" for v in offset) + "\n")
        gt_path = save_geometry(d / "gt.obj", gt)
        to_norm = np.eye(4)
        to_norm[:3, :3] *= scale
        to_norm[:3, 3] = -offset * scale
        return {"scene_dir": d, "gt_path": gt_path, "scale": scale, "offset": offset, "to_normalized": to_norm,
                "gt": gt, "lo": lo, "hi": hi, "poses": poses}
    d = root / "scan1"
    (d / "pose").mkdir(parents=True, exist_ok=True)
    (d / "intrinsic").mkdir(parents=True, exist_ok=True)
    c = 0.5 * (np.array(lo) + np.array(hi))
    S = np.eye(4)
    S[:3, :3] *= 3.0
    S[:3, 3] = c
    views = []
    for i in range(n_pose_files or 10 * len(poses)):
        if i % 10 == 0 and i // 10 < len(poses):
            p = poses[i // 10]
            views.append(p)
        else:
            p = np.full((4, 4), -np.inf) if i % 10 == 5 else poses[0]
        np.savetxt(d / "pose" / f"{i}.txt", p, fmt="%.9f")
    np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K4, fmt="%.6f")
    np.savez(d / "cameras.npz", **{f"world_mat_{i}": _world_mat(K, p) for i, p in enumerate(views)},
             **{f"scale_mat_{i}": S for i in range(len(views))})
    if write_images:
        for i in range(len(views)):
            write_texture_image(d / f"{i:06d}_rgb.png", W, H, seed=i)
    gt_path = save_geometry(root / "GTmesh_lowres" / f"{scene}.obj", gt)
    return {"scene_dir": d, "gt_path": gt_path, "scale_mat": S, "gt": gt, "lo": lo, "hi": hi, "poses": views,
            "size": (W, H)}


def write_waymo_fixture(root: Path | str, index: str = "003", n_steps: int = 2, cameras=(0, 1, 2),
                        size=(96, 64), wall_x: float = 20.0, n_points: int = 4000, seed: int = 0,
                        write_images: bool = True) -> dict:
    """A vehicle facing a wall at ``wall_x`` m (ego frame, x forward); LiDAR points on the wall.

    ``root/{index}/`` in the NOTR layout.  Cameras 1/2 are yawed +-30 deg, all at (1.5, 0, 1.6) m in the
    ego frame; the vehicle moves 1 m forward per timestep (ego_pose), so the wall stays at the same ego
    distance only for t = 0 (the LiDAR is generated per timestep in the ego frame).
    Returns ``depth(t, cam, (W, H))``: the exact z-depth map of the wall for a camera at any resolution.
    """
    from murre.benchmarks.waymo import OPENCV_TO_WAYMO

    root = Path(root)
    d = root / index
    for sub in ("images", "ego_pose", "extrinsics", "intrinsics", "lidar"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    W, H = size
    f = 0.8 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    cam_pos = np.array([1.5, 0.0, 1.6])
    yaw = {0: 0.0, 1: np.deg2rad(30), 2: np.deg2rad(-30), 3: np.deg2rad(90), 4: np.deg2rad(-90)}
    c2e_waymo = {}
    for c in cameras:
        a = yaw[c]
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:3, 3] = cam_pos
        c2e_waymo[c] = T
        np.savetxt(d / "extrinsics" / f"{c}.txt", T, fmt="%.9f")
        (d / "intrinsics" / f"{c}.txt").write_text("\n".join(f"{v:.6f}" for v in
                                                              [f, f, K[0, 2], K[1, 2], 0, 0, 0, 0, 0]) + "\n")
    for t in range(n_steps):
        E = np.eye(4)
        E[0, 3] = float(t)  # ego moves along world x
        E[:3, 3] += [1000.0, 2000.0, 10.0]
        np.savetxt(d / "ego_pose" / f"{t:03d}.txt", E, fmt="%.9f")
        wx = wall_x - t  # the wall is fixed in the world
        pts = np.stack([np.full(n_points, wx), rng.uniform(-30, 30, n_points), rng.uniform(-1, 8, n_points)], 1)
        raw = np.zeros((n_points, 14), np.float32)
        raw[:, 3:6] = pts
        raw[:, 13] = rng.integers(0, 5, n_points)
        raw.tofile(d / "lidar" / f"{t:03d}.bin")
        if write_images:
            for c in cameras:
                write_texture_image(d / "images" / f"{t:03d}_{c}.jpg", W, H, seed=t * 10 + c)

    def depth(t: int, cam: int, out_size=None) -> np.ndarray:
        w, h = out_size or (W, H)
        Ks = K.copy()
        Ks[0, 0] *= w / W
        Ks[1, 1] *= h / H
        Ks[0, 2] = (K[0, 2] + 0.5) * w / W - 0.5
        Ks[1, 2] = (K[1, 2] + 0.5) * h / H - 0.5
        c2e = c2e_waymo[cam] @ OPENCV_TO_WAYMO
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # pixel centres under floor() assignment
        ray_c = np.stack([(u - Ks[0, 2]) / Ks[0, 0], (v - Ks[1, 2]) / Ks[1, 1], np.ones_like(u)], -1)
        ray_e = ray_c @ c2e[:3, :3].T
        s = (wall_x - t - c2e[0, 3]) / ray_e[..., 0]
        return np.where(ray_e[..., 0] > 0, s, 0.0).astype(np.float32)

    return {"scene_dir": d, "K": K, "size": (W, H), "depth": depth, "cameras": tuple(cameras), "n_steps": n_steps}
