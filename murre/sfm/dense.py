"""Detector-free dense matching for known cameras: rectified stereo (OpenCV SGBM, left-right checked).

For every selected pair of neighbouring views the two images are rectified with the known relative pose,
SGBM computes the disparity of both views (the right one by matching the mirrored pair), and pixels whose
two disparities disagree are dropped.  Correspondences are sampled on a fixed keypoint grid of each
*original* image (the grid of image ``a`` is the same in every pair that contains ``a``, so one keypoint
can take part in several pairs and COLMAP's tracks span more than two views), mapped back through the
rectification to the original pixel coordinates of the other image, and handed to
:mod:`murre.sfm.correspondences`, which writes them to the COLMAP database as keypoints and matches.
COLMAP then verifies them against the known poses and triangulates them like any other matches.

Conventions: image coordinates are COLMAP's (the centre of pixel (i, j) is at (i + 0.5, j + 0.5)),
cameras are pycolmap cameras of any model (distortion is handled by their ``cam_from_img`` /
``img_from_cam``), poses are world-to-camera.  Everything is vectorised numpy; no loop runs over points.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from murre.sfm.correspondences import PairMatches, grid_points


@dataclass
class DenseOptions:
    """Options of ``sfm.matcher=dense`` (and the pair selection shared with ``sfm.matcher=loftr``)."""

    # views paired with each view (the union of these pairs is matched); 16: the KNN-baseline mesh's F-score still
    # grew to 16 on redkitchen (4 lost 20 %), within 0.3 % of the best on fountain (docs/measurements/sfm.md)
    num_neighbors: int = 16
    min_angle_deg: float = 2.0  # triangulation-angle range of a usable pair, at the views' fixation depth
    max_angle_deg: float = 40.0
    target_angle_deg: float = 10.0  # pairs are ranked by |log(angle / target)|
    max_view_angle_deg: float = 60.0  # maximum angle between the two optical axes
    # keypoint grid spacing in original-image pixels; 0 = auto: longest side / 80 (>= 2), refined to longest side
    # / 160 where those points are precise (mean reprojection error < FINE_GRID_MAX_ERROR of the focal length)
    grid_step: int = 0
    max_image_size: int = 1024  # longest side of the rectified images (SGBM cost grows with their area)
    block_size: int = 5  # SGBM matching block (odd)
    uniqueness_ratio: int = 10  # SGBM: best cost must beat the second best by this many percent
    lr_max_diff: float = 1.0  # left-right check: max disagreement of the two disparities (rectified px)
    max_disparity_spread: float = 1.0  # a grid point is dropped when its 4 disparity samples differ more
    max_error: float = 2.0  # known-pose verification: max epipolar error of a match (px)

    def validate(self) -> None:
        if self.num_neighbors < 1:
            raise ValueError("sfm.dense.num_neighbors must be >= 1")
        if not 0 <= self.min_angle_deg < self.max_angle_deg <= 90:
            raise ValueError("sfm.dense needs 0 <= min_angle_deg < max_angle_deg <= 90")
        if self.grid_step < 0 or self.max_image_size < 64:
            raise ValueError("sfm.dense.grid_step must be >= 0 (0 = auto) and max_image_size >= 64")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError("sfm.dense.block_size must be a positive odd number")
        if self.max_error <= 0:
            raise ValueError("sfm.dense.max_error must be > 0")


# grid_step=0 (auto): the coarse grid first; where its points are precise, the fine one
AUTO_GRID_CELLS = 80  # cells along the longest side: the 1/8 grid of a LoFTR-style matcher at 640 px
FINE_GRID_CELLS = 160
# mean reprojection error / focal length (radians) under which the coarse points count as precise (a probe
# triangulation at 1.5 deg): calibrated captures (DTU, Middlebury) and exact synthetic poses have 0.15-1.9e-4
# and gain from the fine grid; RGB-D trajectories (7-Scenes, fountain) have 10.7-11.9e-4 and lose, their SGBM
# errors are correlated at the fine grid's spacing (docs/measurements/sfm.md, 2026-12-21)
FINE_GRID_MAX_ERROR = 5e-4


def auto_grid_rule() -> list:
    """The rule of ``grid_step=0`` as data, for the fingerprints of what it decides (a changed rule is new work)."""
    return [AUTO_GRID_CELLS, FINE_GRID_CELLS, FINE_GRID_MAX_ERROR]


def auto_grid_step(width: int, height: int, step: int = 0, cells: int = AUTO_GRID_CELLS) -> int:
    """The grid spacing of an image: ``step`` when given, else max(2, round(longest side / cells)).

    80 cells along the longest side is the coarse (1/8) grid of a LoFTR-style matcher at 640 px, the
    density of the DF-SfM points the paper's model was trained with."""
    if step > 0:
        return int(step)
    return max(2, int(round(max(width, height) / float(cells))))


# --------------------------------------------------------------------------------------- pair selection
def _centers_axes(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, t = poses[:, :, :3], poses[:, :, 3]
    centers = -np.einsum("nji,nj->ni", R, t)  # C = -R^T t
    return centers, R[:, 2, :]  # optical axes in world coordinates


BLOCK = 512  # rows of the (N, N) pair computations per block: memory stays O(BLOCK * N) for large scenes


def fixation_depths(poses: np.ndarray) -> np.ndarray:
    """Per camera, the median distance along its optical axis to the point nearest to each other camera's
    optical axis (where the views converge); cameras whose axes meet no other axis in front of both get
    5 x the median distance to their nearest camera.  Scale-free: nothing assumes metres."""
    C, a = _centers_axes(np.asarray(poses, np.float64))
    n = len(C)
    depth = np.full(n, np.nan)
    nearest = np.full(n, np.inf)
    for r0 in range(0, n, BLOCK):  # closest points of the lines C_i + s a_i and C_j + t a_j
        rows = np.arange(r0, min(n, r0 + BLOCK))
        w = C[rows, None, :] - C[None, :, :]  # C_i - C_j
        b = a[rows] @ a.T
        d = np.einsum("ijk,ik->ij", w, a[rows])
        e = np.einsum("ijk,jk->ij", w, a)
        den = 1.0 - b ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (b * e - d) / den
            t = (e - b * d) / den
        ok = (den > np.sin(np.deg2rad(1.0)) ** 2) & (s > 0) & (t > 0)
        ok[np.arange(len(rows)), rows] = False
        dist = np.linalg.norm(w, axis=2)
        dist[np.arange(len(rows)), rows] = np.inf
        nearest[rows] = dist.min(axis=1)
        has = ok.any(axis=1)
        if has.any():
            with np.errstate(all="ignore"):
                depth[rows[has]] = np.nanmedian(np.where(ok[has], s[has], np.nan), axis=1)
    fallback = 5.0 * float(np.median(nearest)) if n > 1 else 1.0
    return np.where(np.isfinite(depth) & (depth > 0), depth, fallback)


def pair_angles(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(triangulation angle at the fixation points, angle between optical axes), both (N, N) in degrees.

    The triangulation angle of (i, j) is the mean of the angles that the baseline subtends at view i's
    fixation point and at view j's."""
    poses = np.asarray(poses, np.float64)
    C, a = _centers_axes(poses)
    X = C + fixation_depths(poses)[:, None] * a  # (N, 3) fixation points
    n = len(C)
    tri = np.empty((n, n))
    for r0 in range(0, n, BLOCK):
        rows = slice(r0, min(n, r0 + BLOCK))
        u = C[rows] - X[rows]  # X_i -> C_i
        v = C[None, :, :] - X[rows, None, :]  # X_i -> C_j
        cos = np.einsum("ik,ijk->ij", u, v) / np.maximum(
            np.linalg.norm(u, axis=1)[:, None] * np.linalg.norm(v, axis=2), 1e-300)
        tri[rows] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    tri = 0.5 * (tri + tri.T)
    view = np.degrees(np.arccos(np.clip(a @ a.T, -1, 1)))
    return tri, view


def select_pairs(poses: np.ndarray, num_neighbors: int = DenseOptions.num_neighbors, min_angle_deg: float = 2.0,
                 max_angle_deg: float = 40.0, max_view_angle_deg: float = 60.0,
                 visible: np.ndarray | None = None, target_angle_deg: float = 10.0) -> list[tuple[int, int]]:
    """Pairs (i < j) of view indices to match densely: each view's ``num_neighbors`` best partners.

    A partner must have a triangulation angle in [min, max] (see :func:`pair_angles`), optical axes at most
    ``max_view_angle_deg`` apart and, when ``visible`` (N, N) bool is given, see view i's fixation point
    (``visible[i, j]``).  Partners are ranked by how close the angle is to ``target_angle_deg`` on a log
    scale (wider baselines triangulate better, narrower ones match better)."""
    poses = np.asarray(poses, np.float64)
    n = len(poses)
    if n < 2:
        return []
    tri, view = pair_angles(poses)
    ok = (tri >= min_angle_deg) & (tri <= max_angle_deg) & (view <= max_view_angle_deg) & ~np.eye(n, dtype=bool)
    if visible is not None:
        ok &= visible & visible.T
    cost = np.where(ok, np.abs(np.log(np.maximum(tri, 1e-6) / target_angle_deg)), np.inf)
    order = np.argsort(cost, axis=1, kind="stable")[:, :num_neighbors]
    i = np.repeat(np.arange(n), order.shape[1])
    j = order.ravel()
    keep = np.isfinite(cost[i, j])
    pairs = np.unique(np.sort(np.stack([i[keep], j[keep]], 1), axis=1), axis=0)
    return [(int(p), int(q)) for p, q in pairs]


def fixation_visibility(poses: np.ndarray, cameras: Sequence) -> np.ndarray:
    """visible[i, j]: view i's fixation point projects inside image j (in front of camera j)."""
    poses = np.asarray(poses, np.float64)
    C, a = _centers_axes(poses)
    X = C + fixation_depths(poses)[:, None] * a
    n = len(poses)
    vis = np.zeros((n, n), bool)
    for j, cam in enumerate(cameras):  # one vectorised projection per camera
        Xc = X @ poses[j, :, :3].T + poses[j, :, 3]
        uv = cam.img_from_cam(Xc)
        vis[:, j] = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0) \
            & (uv[:, 1] <= cam.height)
    return vis


# ------------------------------------------------------------------------------------------ rectification
@dataclass
class Rectification:
    """A rectified stereo pair: both views rotated to a common orientation whose x axis is the baseline.

    A point seen at rectified pixel (u1, v) in view 1 is at (u1 - d, v) in view 2, with disparity
    ``d = f * baseline / Z + (cx[0] - cx[1])`` (Z: depth along the common axis)."""

    rect_from_cam: np.ndarray  # (2, 3, 3) rotations, camera -> rectified frame
    f: float
    cx: np.ndarray  # (2,) principal point x of each rectified view
    cy: float
    width: int  # common size of both rectified images
    height: int
    baseline: float
    rect_from_world: np.ndarray  # (3, 3)
    center1: np.ndarray  # (3,) camera centre of view 1 (origin of the rectified frame)

    def disparity_of(self, X: np.ndarray) -> np.ndarray:
        """Disparity of world points (N, 3) (NaN behind the rectified cameras)."""
        Z = (np.asarray(X, np.float64).reshape(-1, 3) - self.center1) @ self.rect_from_world[2]
        with np.errstate(divide="ignore"):
            return np.where(Z > 0, self.f * self.baseline / Z, np.nan) + (self.cx[0] - self.cx[1])

    def to_rect(self, k: int, camera, xy: np.ndarray) -> np.ndarray:
        """Original-image pixels (N, 2) of view k -> rectified pixels (N, 2); NaN where not representable."""
        n = camera.cam_from_img(np.asarray(xy, np.float64).reshape(-1, 2))
        ray = np.concatenate([n, np.ones((len(n), 1))], 1) @ self.rect_from_cam[k].T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = ray[:, :2] / ray[:, 2:3] * self.f + np.array([self.cx[k], self.cy])
        uv[~(ray[:, 2] > 1e-6)] = np.nan
        return uv

    def from_rect(self, k: int, camera, uv: np.ndarray) -> np.ndarray:
        """Rectified pixels (N, 2) of view k -> original-image pixels (N, 2); NaN behind the camera."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        ray = np.concatenate([(uv - np.array([self.cx[k], self.cy])) / self.f, np.ones((len(uv), 1))], 1)
        cam_ray = ray @ self.rect_from_cam[k]  # R^T applied to row vectors
        return camera.img_from_cam(cam_ray)

    def maps(self, k: int, camera) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (OpenCV convention: integer pixel centres) of rectified view k."""
        if camera.model.name in ("PINHOLE", "SIMPLE_PINHOLE"):  # OpenCV's map, same maths, in C++
            import cv2

            K = camera.calibration_matrix().copy()
            K[:2, 2] -= 0.5  # COLMAP -> OpenCV pixel convention
            P = np.array([[self.f, 0, self.cx[k] - 0.5], [0, self.f, self.cy - 0.5], [0, 0, 1.0]])
            return cv2.initUndistortRectifyMap(K, None, self.rect_from_cam[k], P, (self.width, self.height),
                                               cv2.CV_32FC1)
        gy, gx = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        src = self.from_rect(k, camera, np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5], 1)) - 0.5
        src = np.where(np.isfinite(src), src, -1e6).astype(np.float32)
        return src[:, 0].reshape(self.height, self.width), src[:, 1].reshape(self.height, self.width)


def _border(camera, n: int = 32) -> np.ndarray:
    w, h = float(camera.width), float(camera.height)
    t = np.linspace(0.0, 1.0, n)
    return np.concatenate([np.stack([t * w, np.zeros(n)], 1), np.stack([t * w, np.full(n, h)], 1),
                           np.stack([np.zeros(n), t * h], 1), np.stack([np.full(n, w), t * h], 1)])


def rectify_pair(cam1, pose1: np.ndarray, cam2, pose2: np.ndarray, max_image_size: int = 1024,
                 max_ray_angle_deg: float = 80.0) -> Rectification | None:
    """Rectify two posed views (Fusiello-style: the common x axis is the baseline, the common z axis the
    mean optical axis projected orthogonally to it), or None when it is degenerate (no baseline, the
    epipole close to an image, no common rows).

    The focal length is the mean of the two cameras', reduced so that the rectified images fit in
    ``max_image_size``; each view gets its own horizontal principal point so that its whole image fits."""
    pose1, pose2 = np.asarray(pose1, np.float64), np.asarray(pose2, np.float64)
    (C1, C2), (a1, a2) = _centers_axes(np.stack([pose1, pose2]))
    base = C2 - C1
    b = float(np.linalg.norm(base))
    if b <= 1e-12 * max(1.0, float(np.linalg.norm(C1))):
        return None
    x = base / b
    y = np.cross(a1 + a2, x)
    if np.linalg.norm(y) < 1e-6:
        return None
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    rect_from_world = np.stack([x, y, z])
    R = np.stack([rect_from_world @ pose1[:, :3].T, rect_from_world @ pose2[:, :3].T])
    min_z = np.cos(np.deg2rad(max_ray_angle_deg))
    boxes = []
    for k, cam in enumerate((cam1, cam2)):
        n = cam.cam_from_img(_border(cam))
        ray = np.concatenate([n, np.ones((len(n), 1))], 1) @ R[k].T
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        if not np.all(ray[:, 2] > min_z):  # a border ray is (nearly) orthogonal to the common axis
            return None
        p = ray[:, :2] / ray[:, 2:3]
        boxes.append((p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()))
    (x0a, x1a, y0a, y1a), (x0b, x1b, y0b, y1b) = boxes
    y0, y1 = max(y0a, y0b), min(y1a, y1b)
    if y1 <= y0:
        return None
    f = 0.5 * (cam1.mean_focal_length() + cam2.mean_focal_length())
    extent = max(x1a - x0a, x1b - x0b, y1 - y0)
    f = min(f, max_image_size / extent)
    width = int(np.ceil(max(x1a - x0a, x1b - x0b) * f))
    height = int(np.ceil((y1 - y0) * f))
    if width < 16 or height < 16:
        return None
    return Rectification(R, float(f), np.array([-x0a * f, -x0b * f]), float(-y0 * f), width, height, b,
                         rect_from_world, C1)


# ------------------------------------------------------------------------------------------------ stereo
def _sgbm(left: np.ndarray, right: np.ndarray, min_disp: int, num_disp: int, opts: DenseOptions) -> np.ndarray:
    """SGBM disparity of ``left`` (x_right = x_left - d) for d in [min_disp, min_disp + num_disp), any sign:
    the images are placed on zero-padded canvases so that OpenCV searches [0, num) only; NaN = no match."""
    import cv2

    h, w = left.shape
    wr = right.shape[1]
    num = int(16 * np.ceil(max(num_disp, 16) / 16))
    pl, pr = num + max(-min_disp, 0), num + max(min_disp, 0)  # canvas disparity = d - min_disp
    wc = max(pl + w, pr + wr)
    L = np.zeros((h, wc), np.uint8)
    R = np.zeros((h, wc), np.uint8)
    L[:, pl:pl + w] = left
    R[:, pr:pr + wr] = right
    bs = opts.block_size
    m = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                              disp12MaxDiff=-1, preFilterCap=63, uniquenessRatio=opts.uniqueness_ratio,
                              speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = m.compute(L, R)[:, pl:pl + w].astype(np.float32) / 16.0
    d[d < 0] = np.nan  # SGBM marks failures with minDisparity - 1
    return d + float(pr - pl)


def lr_check(d_self: np.ndarray, d_other: np.ndarray, sign: float, max_diff: float) -> np.ndarray:
    """``d_self`` with NaN where the other view disagrees: pixel x of this view matches x + sign * d_self(x)
    of the other view (sign -1 for the left view, +1 for the right), whose disparity must be within
    ``max_diff`` of d_self(x)."""
    h, w = d_self.shape[0], d_other.shape[1]
    xo = np.arange(d_self.shape[1])[None, :] + sign * d_self
    ok = np.isfinite(xo)
    xi = np.clip(np.rint(np.where(ok, xo, -1)), -1, w).astype(np.int64)
    ok &= (xi >= 0) & (xi < w)
    rows = np.broadcast_to(np.arange(h)[:, None], d_self.shape)
    other = d_other[rows, np.clip(xi, 0, w - 1)]
    with np.errstate(invalid="ignore"):
        ok &= np.abs(d_self - other) <= max_diff
    return np.where(ok, d_self, np.nan)


def stereo_disparities(left: np.ndarray, right: np.ndarray, valid_left: np.ndarray, valid_right: np.ndarray,
                       d_far: float, d_near: float, opts: DenseOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """Left-right checked disparities of a rectified pair (x_right = x_left - d_left, x_left = x_right + d_right).

    The search range comes from a coarse pass (1/4 resolution) over [d_far, d_near] (the disparities of
    the farthest and nearest plausible depths) and the percentiles 0.5/99.5 of its checked disparities,
    widened by 10 % and 8 px.  None when the coarse pass finds too few consistent pixels (no overlap or no
    texture)."""
    import cv2

    h, w = left.shape

    def both(L, R, VL, VR, lo, num, o):
        # the right view's disparity from the mirrored pair (R, L): x' = width - 1 - x turns x_l = x_r + d
        # into x'_r = x'_l + d + (width_R - width_L), so the mirrored search shifts by that difference
        m = R.shape[1] - L.shape[1]
        dl = np.where(VL, _sgbm(L, R, lo, num, o), np.nan)
        dr = np.where(VR, _sgbm(R[:, ::-1].copy(), L[:, ::-1].copy(), lo + m, num, o)[:, ::-1] - m, np.nan)
        return dl, dr

    c = 4 if min(h, w) >= 128 else 1
    small = [cv2.resize(im, (im.shape[1] // c, im.shape[0] // c), interpolation=cv2.INTER_AREA) for im in (left, right)]
    vs = [cv2.resize(v.astype(np.uint8), (v.shape[1] // c, v.shape[0] // c), interpolation=cv2.INTER_NEAREST) > 0
          for v in (valid_left, valid_right)]
    lo_c = int(np.floor(d_far / c)) - 2
    num_c = int(np.clip(np.ceil((d_near - d_far) / c) + 4, 16, 4 * (w // c) + 16))
    dl_c, dr_c = both(small[0], small[1], vs[0], vs[1], lo_c, num_c, replace(opts, block_size=min(opts.block_size, 5)))
    good = lr_check(dl_c, dr_c, -1.0, 1.0)
    good = good[np.isfinite(good)]
    if good.size < 50:
        return None
    lo, num = disparity_range(good * c, w)
    dl, dr = both(left, right, valid_left, valid_right, lo, num, opts)
    return lr_check(dl, dr, -1.0, opts.lr_max_diff), lr_check(dr, dl, 1.0, opts.lr_max_diff)


def disparity_range(d: np.ndarray, width: int, min_margin: float = 8.0) -> tuple[int, int]:
    """(min disparity, number of disparities) covering the coarse disparities ``d`` (full-resolution px).

    The range spans the percentiles 0.5 / 99.5, widened by 10 % and ``min_margin`` px.  A tail cluster
    separated from the main body by an empty gap wider than 4 % of the image width and holding under 10 %
    of the pixels is left out: such islands are mostly repeated texture matched at the wrong period, and
    they would multiply the cost of the fine pass (which scales with the range)."""
    v = np.sort(np.asarray(d, np.float64).ravel())
    n = len(v)
    gaps = np.flatnonzero(np.diff(v) > 0.04 * width)  # v[g] and v[g + 1] are separated
    lo_i, hi_i = 0, n
    for g in gaps[::-1]:  # from the top: drop small upper islands
        if n - (g + 1) < 0.1 * n and g + 1 < hi_i:
            hi_i = g + 1
    for g in gaps:  # from the bottom
        if g + 1 < 0.1 * n and g + 1 > lo_i:
            lo_i = g + 1
    p_lo, p_hi = np.percentile(v[lo_i:hi_i], [0.5, 99.5])
    margin = max(min_margin, 0.1 * (p_hi - p_lo))
    lo = int(np.floor(p_lo - margin))
    return lo, int(np.ceil(p_hi + margin - lo))


def sample_disparity(disp: np.ndarray, uv: np.ndarray, max_spread: float) -> np.ndarray:
    """Bilinear disparity at rectified COLMAP-convention points (N, 2); NaN unless all 4 neighbours are
    valid and within ``max_spread`` of each other (no interpolation across depth edges)."""
    h, w = disp.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    ok = np.isfinite(x) & np.isfinite(y)
    x0 = np.floor(np.where(ok, x, -2)).astype(np.int64)
    y0 = np.floor(np.where(ok, y, -2)).astype(np.int64)
    ok &= (x0 >= 0) & (x0 < w - 1) & (y0 >= 0) & (y0 < h - 1)
    x0, y0 = np.where(ok, x0, 0), np.where(ok, y0, 0)
    q = np.stack([disp[y0, x0], disp[y0, x0 + 1], disp[y0 + 1, x0], disp[y0 + 1, x0 + 1]], 1)
    spread = q.max(1) - q.min(1)  # NaN when a neighbour is invalid
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(spread) & (spread <= max_spread)
    fx, fy = x - x0, y - y0
    d = (q[:, 0] * (1 - fx) * (1 - fy) + q[:, 1] * fx * (1 - fy) + q[:, 2] * (1 - fx) * fy + q[:, 3] * fx * fy)
    return np.where(ok, d, np.nan)


def _valid_mask(mx: np.ndarray, my: np.ndarray, camera, erode: int) -> np.ndarray:
    import cv2

    v = ((mx >= 0) & (mx <= camera.width - 1) & (my >= 0) & (my <= camera.height - 1)).astype(np.uint8)
    if erode > 0:
        v = cv2.erode(v, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    return v > 0


def match_pair(img1: np.ndarray, cam1, pose1, img2: np.ndarray, cam2, pose2, grid1: np.ndarray,
               grid2: np.ndarray, depth_hint: np.ndarray, opts: DenseOptions) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None:
    """Dense correspondences of one pair, both ways: ((indices into grid1, their points in image 2),
    (indices into grid2, their points in image 1)); None when the pair cannot be rectified or matched.

    ``img1``/``img2`` are 8-bit grayscale original images; ``grid1``/``grid2`` (G, 2) their keypoint grids;
    ``depth_hint`` (K, 3) world points at typical scene depth (the views' fixation points): the disparity
    search covers depths from 0.4 x the nearest of them to infinity."""
    import cv2

    rect = rectify_pair(cam1, pose1, cam2, pose2, opts.max_image_size)
    if rect is None:
        return None
    rims, valids = [], []
    for k, (img, cam) in enumerate(((img1, cam1), (img2, cam2))):
        mx, my = rect.maps(k, cam)
        rims.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0))
        valids.append(_valid_mask(mx, my, cam, opts.block_size // 2 + 1))
    d_far = float(rect.cx[0] - rect.cx[1])  # points at infinity
    hint = rect.disparity_of(depth_hint)
    if not np.isfinite(hint).any():
        return None
    d_near = d_far + (float(np.nanmax(hint)) - d_far) / 0.4
    # crop both views to their valid columns and the rows valid in both (disparities shift by c0l - c0r)
    rows = np.flatnonzero(valids[0].any(1) & valids[1].any(1))
    if rows.size < 16:
        return None
    r0, r1 = int(rows[0]), int(rows[-1]) + 1
    (c0l, c1l), (c0r, c1r) = [(int(c[0]), int(c[-1]) + 1) for c in (np.flatnonzero(v[r0:r1].any(0)) for v in valids)]
    shift = float(c0l - c0r)
    crop = stereo_disparities(rims[0][r0:r1, c0l:c1l], rims[1][r0:r1, c0r:c1r], valids[0][r0:r1, c0l:c1l],
                              valids[1][r0:r1, c0r:c1r], d_far - shift, d_near - shift, opts)
    if crop is None:
        return None
    disp = [np.full((rect.height, rect.width), np.nan, np.float32) for _ in range(2)]
    disp[0][r0:r1, c0l:c1l] = crop[0] + shift
    disp[1][r0:r1, c0r:c1r] = crop[1] + shift
    out = []
    for k, (grid, cam, other_cam, sign) in enumerate(((grid1, cam1, cam2, -1.0), (grid2, cam2, cam1, 1.0))):
        uv = rect.to_rect(k, cam, grid)
        d = sample_disparity(disp[k], uv, opts.max_disparity_spread)
        keep = np.flatnonzero(np.isfinite(d))
        uv_other = uv[keep].copy()
        uv_other[:, 0] += sign * d[keep]
        inside = _inside(uv_other, rect.width, rect.height)
        inside[inside] &= _valid_at(valids[1 - k], uv_other[inside])
        keep, uv_other = keep[inside], uv_other[inside]
        xy = rect.from_rect(1 - k, other_cam, uv_other)
        ok = np.isfinite(xy).all(1) & (xy[:, 0] >= 0) & (xy[:, 0] < other_cam.width) & (xy[:, 1] >= 0) \
            & (xy[:, 1] < other_cam.height)
        out.append((keep[ok], xy[ok].astype(np.float32)))
    return out[0], out[1]


def _inside(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    return (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def _valid_at(valid: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return valid[np.floor(uv[:, 1]).astype(np.int64), np.floor(uv[:, 0]).astype(np.int64)]


def known_view_pairs(rec, opts: DenseOptions) -> list[tuple[int, int]]:
    """The pairs of neighbouring views of a posed reconstruction (indices into its sorted image ids)."""
    ids = sorted(rec.images)
    cams = [rec.cameras[rec.images[i].camera_id] for i in ids]
    poses = np.stack([rec.images[i].cam_from_world().matrix() for i in ids])
    return select_pairs(poses, opts.num_neighbors, opts.min_angle_deg, opts.max_angle_deg, opts.max_view_angle_deg,
                        visible=fixation_visibility(poses, cams), target_angle_deg=opts.target_angle_deg)


def dense_pair_matches(rec, pairs: list[tuple[int, int]], opts: DenseOptions, read_gray: Callable,
                       log: Callable[[str], None] = print, cells: int = AUTO_GRID_CELLS,
                       ) -> tuple[dict[int, np.ndarray], list[PairMatches], dict]:
    """SGBM correspondences for ``pairs`` (indices into the sorted image ids) of a posed reconstruction;
    ``read_gray(k)`` gives image k as 8-bit grayscale; ``cells``: the automatic grid's cells along the longest
    side (``opts.grid_step`` > 0 overrides it).  Returns (keypoint grid per image id, PairMatches, stats)."""
    ids = sorted(rec.images)
    images = [rec.images[i] for i in ids]
    cams = [rec.cameras[im.camera_id] for im in images]
    poses = np.stack([im.cam_from_world().matrix() for im in images])
    C, axes = _centers_axes(poses)
    fixation = C + fixation_depths(poses)[:, None] * axes
    steps = [auto_grid_step(c.width, c.height, opts.grid_step, cells) for c in cams]
    grids = {ids[k]: grid_points(c.width, c.height, steps[k]) for k, c in enumerate(cams)}
    out: list[PairMatches] = []
    skipped = 0
    log(f"[sfm] dense stereo (SGBM) on {len(pairs)} view pairs, grid step {min(steps)}"
        + (f"-{max(steps)}" if max(steps) > min(steps) else "") + " px")
    for a, b in pairs:
        r = match_pair(read_gray(a), cams[a], poses[a], read_gray(b), cams[b], poses[b], grids[ids[a]],
                       grids[ids[b]], fixation[[a, b]], opts)
        if r is None:
            skipped += 1
            continue
        (ia, xb), (ib, xa) = r
        out.append(PairMatches(ids[a], ids[b], ia, xb))
        out.append(PairMatches(ids[b], ids[a], ib, xa))
    return grids, out, {"pairs": len(pairs), "pairs_unmatched": skipped, "grid_step": [min(steps), max(steps)]}
