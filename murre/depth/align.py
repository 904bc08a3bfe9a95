"""Alignment of predicted depth to the SfM depth: ``d_sfm ~ scale * d_pred + shift``.

Methods: ``"ransac"`` (seeded; minimal 2-point samples, inliers by an explicit residual threshold
relative to the SfM depth range, best consensus, least-squares refit on the inliers), ``"least_squares"``
and ``"none"``.  Failure modes never crash: too few points, a degenerate fit (constant prediction) or a
non-positive scale fall back to a defined estimate (the release's mean-ratio scale, or the identity when
there is nothing to fit), with an :class:`AlignmentWarning`; the result records the reason.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["Alignment", "AlignmentWarning", "ALIGNMENT_METHODS", "fit_alignment", "align_depth"]

ALIGNMENT_METHODS = ("ransac", "least_squares", "none")


class AlignmentWarning(UserWarning):
    """An alignment fell back to a simpler estimate."""


@dataclass(frozen=True)
class Alignment:
    scale: float = 1.0
    shift: float = 0.0
    method: str = "none"
    num_points: int = 0
    num_inliers: int = 0
    fallback: str | None = None  # why a fallback was used, None when the method worked as asked

    def apply(self, depth):
        return depth * self.scale + self.shift


def _lstsq(p: np.ndarray, t: np.ndarray) -> tuple[float, float] | None:
    pm, tm = p.mean(), t.mean()
    var = ((p - pm) ** 2).sum()
    if var <= 1e-12 * max(1.0, float((p ** 2).sum())):
        return None
    a = float(((p - pm) * (t - tm)).sum() / var)
    return a, float(tm - a * pm)


def _mean_ratio(p: np.ndarray, t: np.ndarray) -> float | None:
    mp = float(np.mean(p))
    if not np.isfinite(mp) or abs(mp) < 1e-12:
        return None
    s = float(np.mean(t)) / mp
    return s if s > 0 else None


def _fallback(p, t, method, reason, n, warn) -> Alignment:
    s = _mean_ratio(p, t) if len(p) else None
    if warn:
        what = f"mean-ratio scale {s:.6g}" if s is not None else "identity"
        warnings.warn(f"{method} alignment: {reason}; using {what}", AlignmentWarning, stacklevel=3)
    if s is None:
        return Alignment(1.0, 0.0, method, n, 0, reason)
    return Alignment(s, 0.0, method, n, n, reason)


def fit_alignment(
    pred: np.ndarray,
    target: np.ndarray,
    method: str = "ransac",
    residual_threshold: float = 0.02,
    max_trials: int = 1000,
    min_points: int = 10,
    seed: int = 0,
    refit_iters: int = 2,
    warn: bool = True,
) -> Alignment:
    """Fit ``target ~ scale * pred + shift`` on 1-D samples.

    ``residual_threshold`` is relative to the target's depth range (P98 - P2); a point is an inlier when
    ``|scale * pred + shift - target| <= residual_threshold * range``.  ``min_points``: below this many
    finite samples RANSAC and least squares fall back (see module docstring).
    """
    if method not in ALIGNMENT_METHODS:
        raise ValueError(f"alignment method must be one of {ALIGNMENT_METHODS}, got {method!r}")
    p = np.asarray(pred, dtype=np.float64).ravel()
    t = np.asarray(target, dtype=np.float64).ravel()
    if p.shape != t.shape:
        raise ValueError(f"pred and target sizes differ: {p.size} vs {t.size}")
    ok = np.isfinite(p) & np.isfinite(t)
    p, t = p[ok], t[ok]
    n = int(p.size)
    if method == "none":
        return Alignment(1.0, 0.0, "none", n, n)
    if n < max(min_points, 2):
        return _fallback(p, t, method, f"too few points ({n} < {max(min_points, 2)})", n, warn)

    if method == "least_squares":
        fit = _lstsq(p, t)
        if fit is None:
            return _fallback(p, t, method, "degenerate fit (constant prediction)", n, warn)
        if fit[0] <= 0:
            return _fallback(p, t, method, f"non-positive scale {fit[0]:.3g}", n, warn)
        return Alignment(fit[0], fit[1], method, n, n)

    lo, hi = np.percentile(t, [2, 98])
    thr = residual_threshold * max(float(hi - lo), 1e-12 * max(1.0, abs(float(hi))))
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, size=max_trials)
    j = rng.integers(0, n - 1, size=max_trials)
    j = j + (j >= i)  # distinct pairs
    dp = p[j] - p[i]
    good = np.abs(dp) > 1e-12 * max(1.0, float(np.abs(p).max()))
    a = np.where(good, (t[j] - t[i]) / np.where(good, dp, 1.0), 0.0)
    b = t[i] - a * p[i]
    keep = good & (a > 0)
    if not keep.any():
        return _fallback(p, t, method, "no sample gave a positive-scale fit", n, warn)
    a, b = a[keep], b[keep]
    best_count, best_cost, best = -1, np.inf, None
    chunk = max(1, int(2 ** 22 // max(n, 1)))
    for s0 in range(0, a.size, chunk):
        r = np.abs(a[s0:s0 + chunk, None] * p[None, :] + b[s0:s0 + chunk, None] - t[None, :])
        inl = r <= thr
        cnt = inl.sum(1)
        cost = np.where(inl, r, thr).sum(1)  # MSAC-style tie-break among equal counts
        order = np.lexsort((cost, -cnt))[0]
        if cnt[order] > best_count or (cnt[order] == best_count and cost[order] < best_cost):
            best_count, best_cost, best = int(cnt[order]), float(cost[order]), (a[s0 + order], b[s0 + order])
    sa, sb = best
    inliers = np.abs(sa * p + sb - t) <= thr
    for _ in range(max(1, refit_iters)):
        if inliers.sum() < 2:
            break
        fit = _lstsq(p[inliers], t[inliers])
        if fit is None:
            break
        sa, sb = fit
        r = np.abs(sa * p + sb - t)
        # Tighten the band to the inliers' own noise (4 robust sigmas), never beyond the threshold:
        # gross outliers that happen to fall inside a wide band no longer bias the refit.
        sigma = 1.4826 * float(np.median(r[inliers]))
        new = r <= min(thr, max(4.0 * sigma, 1e-12 * thr))
        if new.sum() < 2 or np.array_equal(new, inliers):
            inliers = new if new.sum() >= 2 else inliers
            break
        inliers = new
    if sa <= 0:
        return _fallback(p, t, method, f"non-positive scale {sa:.3g} after refit", n, warn)
    return Alignment(float(sa), float(sb), method, n, int(inliers.sum()))


def align_depth(
    pred_depth: np.ndarray,
    sparse_depth: np.ndarray,
    valid: np.ndarray | None = None,
    method: str = "ransac",
    **kwargs,
) -> tuple[np.ndarray, Alignment]:
    """Align a dense predicted depth map to a sparse depth map of the same size.

    ``valid`` defaults to finite, positive sparse depth.  Returns the aligned depth (float32) and the fit.
    """
    pred_depth = np.asarray(pred_depth)
    sparse_depth = np.asarray(sparse_depth)
    if pred_depth.shape != sparse_depth.shape:
        raise ValueError(f"pred_depth {pred_depth.shape} and sparse_depth {sparse_depth.shape} differ in shape")
    if valid is None:
        valid = np.isfinite(sparse_depth) & (sparse_depth > 0)
    valid = np.asarray(valid, bool) & np.isfinite(pred_depth)
    fit = fit_alignment(pred_depth[valid], sparse_depth[valid], method=method, **kwargs)
    return fit.apply(pred_depth.astype(np.float32)).astype(np.float32), fit
