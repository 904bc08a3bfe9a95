"""The report's 3D content: an interactive view (plotly.js, embedded in the page: no network at view time) of
the fused mesh (decimated) or point cloud with the SfM cameras as frusta and the sparse points, and a static
top view of the camera layout (a PNG, for print).

"Up" is not known in an SfM frame; it is estimated as the cameras' mean up axis (-y of the OpenCV camera),
or, when the cameras disagree (pointing up and down), the normal of the plane the camera centres spread in."""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.fusion.ply import read_mesh_ply, read_points_ply

__all__ = ["Scene3D", "build_scene3d", "estimate_up", "frustum_lines", "decimate", "top_view_png", "plotly_js"]


@dataclass
class Scene3D:
    figure_json: str  # plotly figure (data + layout), "</" escaped for a <script> block
    source: str  # "mesh", "points" or "sfm points"
    shown: int  # triangles (mesh) or points drawn
    total: int  # triangles / points in the file
    cameras: int
    sparse_points: int
    layout_png: bytes  # the top view


def plotly_js() -> str:
    """plotly.js as shipped inside the ``plotly`` package (offline)."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def estimate_up(cam_from_world: Sequence[np.ndarray]) -> np.ndarray:
    """A unit "up" vector of the world frame: minus the mean of the cameras' y axes (OpenCV: y points down in
    the image), or the normal of the camera centres' best-fit plane when those disagree."""
    Rs = np.array([np.asarray(T)[:, :3] for T in cam_from_world], np.float64)
    ys = Rs[:, 1, :]  # camera y axis in world coordinates (row 1 of R)
    m = -ys.mean(axis=0)
    if np.linalg.norm(m) > 0.5 or len(Rs) < 3:
        return m / max(np.linalg.norm(m), 1e-12)
    C = np.array([-R.T @ np.asarray(T)[:, 3] for R, T in zip(Rs, cam_from_world)])
    _, _, vt = np.linalg.svd(C - C.mean(0), full_matrices=False)
    n = vt[-1]
    return n if n @ m >= 0 else -n


def frustum_lines(views, size: float) -> np.ndarray:
    """(N, 3) polyline vertices of every view's frustum (apex to the four image corners at depth ``size``,
    then the image rectangle), views separated by NaN rows (plotly's gaps)."""
    out = []
    for v in views:
        T = np.asarray(v.cam_from_world, np.float64)
        R, t = T[:, :3], T[:, 3]
        C = -R.T @ t
        Kinv = np.linalg.inv(np.asarray(v.K, np.float64))
        corners = np.array([[0, 0, 1], [v.width, 0, 1], [v.width, v.height, 1], [0, v.height, 1]], np.float64)
        X = (corners @ Kinv.T) * size  # camera frame, z = size
        W = (X - t) @ R  # R^T (x - t)
        a, b, c, d = W
        out += [C, a, b, C, c, d, C, np.full(3, np.nan), a, b, c, d, a, np.full(3, np.nan)]
    return np.array(out, np.float64).reshape(-1, 3)


def decimate(V: np.ndarray, F: np.ndarray, C: np.ndarray | None, max_triangles: int):
    """A mesh of at most ``max_triangles`` (Open3D's quadric decimation, colours kept)."""
    if len(F) <= max_triangles:
        return V, F, C
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(V, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(F, np.int32)))
    if C is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(C, np.float64))
    d = m.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
    Fd = np.asarray(d.triangles)
    if len(Fd) > max_triangles:  # quadric decimation may stop a little above the target
        Fd = Fd[np.random.default_rng(0).choice(len(Fd), max_triangles, replace=False)]
    return (np.asarray(d.vertices), Fd, np.asarray(d.vertex_colors) if d.has_vertex_colors() else None)


def _hex(C: np.ndarray | None, n: int, default: str) -> list[str] | str:
    if C is None or len(C) != n:
        return default
    c = np.asarray(C)
    c = c if c.dtype == np.uint8 else np.clip(np.asarray(c, np.float64) * 255 + 0.5, 0, 255).astype(np.uint8)
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in c.reshape(-1, 3)]


def _subsample(n: int, k: int, seed: int = 0) -> np.ndarray:
    return np.arange(n) if n <= k else np.sort(np.random.default_rng(seed).choice(n, k, replace=False))


def top_view_png(points: np.ndarray, views, up: np.ndarray, size: float, units: str) -> bytes:
    """The camera layout seen from above (along ``-up``): sparse points in grey, each camera a dot with its
    viewing direction, every few cameras named."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    up = up / max(np.linalg.norm(up), 1e-12)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    B = np.stack([e1, e2], 1)  # world -> (a, b) on the ground plane
    Rs = [np.asarray(v.cam_from_world, np.float64)[:, :3] for v in views]
    C = np.array([-R.T @ np.asarray(v.cam_from_world, np.float64)[:, 3] for R, v in zip(Rs, views)])
    D = np.array([R[2] for R in Rs])  # viewing direction (camera z axis) in world coordinates
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=100)
    if len(points):
        p2 = np.asarray(points, np.float64) @ B
        ax.scatter(p2[:, 0], p2[:, 1], s=0.5, c="#9e9e9e", alpha=0.6, linewidths=0, label="SfM points")
    c2, d2 = C @ B, D @ B
    ax.scatter(c2[:, 0], c2[:, 1], s=14, c="#d62728", zorder=3, label=f"cameras ({len(views)})")
    ax.quiver(c2[:, 0], c2[:, 1], d2[:, 0], d2[:, 1], color="#d62728", angles="xy", scale_units="xy",
              scale=1.0 / max(size, 1e-12), width=0.004, zorder=3)
    step = max(1, len(views) // 12)
    for i in range(0, len(views), step):
        ax.annotate(Path(views[i].name).stem, c2[i], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{units}")
    ax.set_ylabel(f"{units}")
    ax.set_title("Camera layout, top view (up estimated from the cameras)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, markerscale=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def build_scene3d(work_dir: Path | str, views, sfm_points: np.ndarray, sfm_colors: np.ndarray | None,
                  max_triangles: int, max_points: int, units: str = "SfM units") -> Scene3D:
    """The interactive figure and the top view of a work folder's fused geometry, cameras and SfM points."""
    import plotly.graph_objects as go

    work = Path(work_dir)
    C = np.array([-np.asarray(v.cam_from_world)[:, :3].T @ np.asarray(v.cam_from_world)[:, 3] for v in views])
    P = np.asarray(sfm_points, np.float64).reshape(-1, 3)
    ref = P if len(P) else C
    extent = float(np.linalg.norm(np.percentile(ref, 98, axis=0) - np.percentile(ref, 2, axis=0))) if len(ref) else 1.0
    size = 0.06 * max(extent, 1e-9)
    traces, source, shown, total = [], "sfm points", 0, 0
    mesh, pts = work / "mesh.ply", work / "points.ply"
    if mesh.is_file():
        V, F, Cv = read_mesh_ply(mesh)
        if len(F):
            total = len(F)
            V, F, Cv = decimate(V, F, Cv, max_triangles)
            shown, source = len(F), "mesh"
            traces.append(go.Mesh3d(x=V[:, 0].astype(np.float32), y=V[:, 1].astype(np.float32),
                                    z=V[:, 2].astype(np.float32), i=F[:, 0].astype(np.int32),
                                    j=F[:, 1].astype(np.int32), k=F[:, 2].astype(np.int32),
                                    vertexcolor=_hex(Cv, len(V), None) if Cv is not None else None,
                                    color=None if Cv is not None else "#b0bec5", flatshading=False,
                                    name=f"mesh ({shown} of {total} triangles)", showlegend=True, hoverinfo="skip"))
    if source == "sfm points" and pts.is_file():
        Q, Cq = read_points_ply(pts)
        if len(Q):
            total = len(Q)
            keep = _subsample(len(Q), max_points)
            Q = np.asarray(Q)[keep]
            shown, source = len(Q), "points"
            traces.append(go.Scatter3d(x=Q[:, 0].astype(np.float32), y=Q[:, 1].astype(np.float32),
                                       z=Q[:, 2].astype(np.float32), mode="markers",
                                       marker=dict(size=1.5, color=_hex(None if Cq is None else np.asarray(Cq)[keep],
                                                                        len(Q), "#607d8b")),
                                       name=f"point cloud ({shown} of {total} points)", hoverinfo="skip"))
    keep = _subsample(len(P), max_points)
    Ps = P[keep]
    if len(Ps):
        traces.append(go.Scatter3d(x=Ps[:, 0].astype(np.float32), y=Ps[:, 1].astype(np.float32),
                                   z=Ps[:, 2].astype(np.float32), mode="markers",
                                   marker=dict(size=1.6, color=_hex(None if sfm_colors is None else np.asarray(sfm_colors)[keep],
                                                                    len(Ps), "#455a64")),
                                   name=f"SfM points ({len(Ps)} of {len(P)})", hoverinfo="skip",
                                   visible=True if source == "sfm points" else "legendonly"))
    L = frustum_lines(views, size)
    traces.append(go.Scatter3d(x=L[:, 0], y=L[:, 1], z=L[:, 2], mode="lines", line=dict(color="#d62728", width=3),
                               name=f"cameras ({len(views)})", hoverinfo="skip"))
    traces.append(go.Scatter3d(x=C[:, 0], y=C[:, 1], z=C[:, 2], mode="markers", marker=dict(size=3, color="#d62728"),
                               text=[v.name for v in views], hovertemplate="%{text}<extra></extra>", showlegend=False))
    up = estimate_up([v.cam_from_world for v in views])
    D = np.array([np.asarray(v.cam_from_world)[2, :3] for v in views]).mean(0)
    eye = -D / max(np.linalg.norm(D), 1e-12) * 1.6 + up * 0.8
    axis = dict(visible=False)
    fig = go.Figure(traces)
    fig.update_layout(template="none", height=620, margin=dict(l=0, r=0, t=0, b=0), paper_bgcolor="#ffffff",
                      legend=dict(x=0.01, y=0.99, bgcolor="rgba(255,255,255,0.7)"),
                      scene=dict(aspectmode="data", xaxis=axis, yaxis=axis, zaxis=axis, bgcolor="#ffffff",
                                 camera=dict(up=dict(x=float(up[0]), y=float(up[1]), z=float(up[2])),
                                             eye=dict(x=float(eye[0]), y=float(eye[1]), z=float(eye[2])))))
    fig_json = fig.to_json()  # numpy arrays as base64 typed arrays (plotly.js reads them as they are)
    png = top_view_png(P[_subsample(len(P), 20000)], views, up, size * 2.0, units)
    return Scene3D(fig_json.replace("</", "<\\/"), source, shown, total, len(views), len(P), png)
