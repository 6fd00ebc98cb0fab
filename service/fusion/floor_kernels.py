"""Compiled kernels of `service.fusion.floor` (numba ``@njit(cache=True)``, single-threaded).

Scoring the RANSAC hypotheses is the floor fit's one loop over hypotheses × points (a few hundred
of each); as numpy it builds several K×N temporaries per frame. Kept apart from floor.py so that
editing it does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def score_planes(planes, du, dv, d, below, above, tol_px, tol_rel, below_weight):
    """Per plane: its inliers that agree with their vertical neighbours, minus ``below_weight`` × the
    points clearly below it.

    ``planes``: K×3 float64 ``(a, b, c)`` of ``d = a·du + b·dv + c``; ``du``, ``dv``, ``d``:
    float64 centred pixels and disparities (px); ``below``, ``above``: int64 index of each
    point's vertical neighbour (−1 none). A point is an inlier when ``|d − d̂| ≤ tol_px +
    tol_rel·max(d̂, 0)``; it counts when its neighbours (where they exist) are inliers too; a
    point with ``d < d̂ − 2·tol`` counts −``below_weight`` (nothing on a floor lies below it).
    """
    k_count = planes.shape[0]
    n = d.size
    scores = np.zeros(k_count, np.float64)
    inl = np.zeros(n, np.bool_)
    for k in range(k_count):
        a = planes[k, 0]
        b = planes[k, 1]
        c = planes[k, 2]
        below_count = 0
        for i in range(n):
            pred = a * du[i] + b * dv[i] + c
            tol = tol_px + tol_rel * (pred if pred > 0.0 else 0.0)
            res = d[i] - pred
            inl[i] = abs(res) <= tol
            if res < -2.0 * tol:
                below_count += 1
        good = 0
        for i in range(n):
            if inl[i] and (below[i] < 0 or inl[below[i]]) and (above[i] < 0 or inl[above[i]]):
                good += 1
        scores[k] = good - below_weight * below_count
    return scores


@njit(cache=True)
def _inliers(a, b, c, du, dv, d, below, above, tol_px, tol_rel, raw, inl):
    """Fill ``raw`` (|res| ≤ tol) and ``inl`` (raw, and so are the vertical neighbours); return
    (inliers, points clearly below, sum of the inliers' squared residuals)."""
    n = d.size
    below_count = 0
    for i in range(n):
        pred = a * du[i] + b * dv[i] + c
        tol = tol_px + tol_rel * (pred if pred > 0.0 else 0.0)
        res = d[i] - pred
        raw[i] = abs(res) <= tol
        if res < -2.0 * tol:
            below_count += 1
    count = 0
    ss = 0.0
    for i in range(n):
        ok = raw[i] and (below[i] < 0 or raw[below[i]]) and (above[i] < 0 or raw[above[i]])
        inl[i] = ok
        if ok:
            count += 1
            res = d[i] - (a * du[i] + b * dv[i] + c)
            ss += res * res
    return count, below_count, ss


@njit(cache=True)
def refine_plane(a, b, c, du, dv, d, below, above, tol_px, tol_rel, rounds):
    """Iteratively re-weighted least squares of ``d = a·du + b·dv + c`` on the inliers of
    `score_planes`' rule (Tukey's biweight of res/tol, over tol²), until the inliers stop
    changing or ``rounds`` are done.

    Returns ``(a, b, c, inliers, below, rms_px)`` of the final plane (``rms_px`` NaN without inliers).
    """
    n = d.size
    raw = np.zeros(n, np.bool_)
    inl = np.zeros(n, np.bool_)
    prev = np.zeros(n, np.bool_)
    count, below_count, ss = _inliers(a, b, c, du, dv, d, below, above, tol_px, tol_rel, raw, inl)
    for r in range(rounds):
        if count < 3:
            break
        if r > 0:
            same = True
            for i in range(n):
                if inl[i] != prev[i]:
                    same = False
                    break
            if same:
                break
        prev[:] = inl
        m = np.zeros((3, 3))
        t = np.zeros(3)
        for i in range(n):
            if not inl[i]:
                continue
            pred = a * du[i] + b * dv[i] + c
            tol = tol_px + tol_rel * (pred if pred > 0.0 else 0.0)
            q = (d[i] - pred) / tol
            w = (1.0 - q * q) ** 2 / (tol * tol)
            x0, x1 = du[i], dv[i]
            m[0, 0] += w * x0 * x0
            m[0, 1] += w * x0 * x1
            m[0, 2] += w * x0
            m[1, 1] += w * x1 * x1
            m[1, 2] += w * x1
            m[2, 2] += w
            t[0] += w * x0 * d[i]
            t[1] += w * x1 * d[i]
            t[2] += w * d[i]
        # the symmetric 3×3 system by cofactors (numba's linalg needs scipy's LAPACK)
        m00, m01, m02, m11, m12, m22 = m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2]
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        det = m00 * c00 + m01 * c01 + m02 * c02
        if not (abs(det) > 1e-12 * abs(m00 * m11 * m22)):
            break  # degenerate: the inliers on a line
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        a = (c00 * t[0] + c01 * t[1] + c02 * t[2]) / det
        b = (c01 * t[0] + c11 * t[1] + c12 * t[2]) / det
        c = (c02 * t[0] + c12 * t[1] + c22 * t[2]) / det
        count, below_count, ss = _inliers(a, b, c, du, dv, d, below, above, tol_px, tol_rel, raw, inl)
    rms = np.sqrt(ss / count) if count > 0 else np.nan
    return a, b, c, count, below_count, rms
