"""Compiled kernels of `service.sim.scene_renderer.SceneRenderer` (numba ``@njit(cache=True)``, single-threaded).

- `shadow_kernel`: the contact shadow of one sphere on the floor, multiplied into the image.
- `composite_kernel`: one sphere composited analytically over the image (anti-aliased edge,
  Lambert shade).

Both round to uint8 per channel and mark the ``block``-sized tiles they changed.
Kept apart from scene_renderer.py so that editing it does not invalidate numba's on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def shadow_kernel(
    out, fx, fy, u0, v0, u1, v1, x0, y0, h2, coef, strength, floor, r3, changed, block
):  # pragma: no cover - numba
    """Contact shadow of one sphere (see `service.sim.render.contact_shadow`): out *= 1 - term, per pixel, rounded."""
    inv = 1.0 / (1.0 - floor)
    for v in range(v0, v1 + 1):
        row = v // block
        for u in range(u0, u1 + 1):
            px = fx[v, u] - x0
            py = fy[v, u] - y0
            dist2 = px * px + py * py + h2
            dist3 = max(dist2 * math.sqrt(dist2), r3)
            darkening = min(coef / dist3, strength)
            term = (darkening - floor) * inv
            if term <= 0.0:
                continue
            factor = 1.0 - term
            hit = 0
            for ch in range(3):
                p = out[v, u, ch]
                q = np.uint8(p * factor + 0.5)  # >= 0: truncation rounds
                hit |= q != p
                out[v, u, ch] = q
            if hit:
                changed[row, u // block] = 1


@njit(cache=True, nogil=True, error_model="numpy")
def composite_kernel(
    out, u0, v0, u1, v1, du, dv, cx, cy, cz, k, scale, lx, ly, lz, cl, radius, ambient, b, g, r, changed, block
):  # pragma: no cover - numba
    """One sphere over ``out`` (see `service.sim.scene_renderer.SceneRenderer`'s notes): per pixel with camera ray
    d = (du, dv, 1), the silhouette function g = (d·c)² - |d|²(|c|² - r²) over its gradient is
    the signed distance to the edge (coverage alpha), the Lambert shade of the hit point colours
    it; out = out·(1 - alpha) + colour·alpha, rounded."""
    inv_radius = 1.0 / radius
    for v in range(v0, v1 + 1):
        dvv = dv[v]
        row = v // block
        dc_row = cz + dvv * cy
        dd_row = dvv * dvv + 1.0
        dl_row = lz + dvv * ly
        for u in range(u0, u1 + 1):
            duu = du[u]
            dc = duu * cx + dc_row  # d·c
            dd = duu * duu + dd_row  # |d|^2
            gg = dc * dc - dd * k  # >= 0 inside the silhouette
            gu = dc * cx - duu * k  # (f / 2) dg/du
            gv = dc * cy - dvv * k
            norm = math.sqrt(gu * gu + gv * gv) * scale
            if norm > 0.0:
                alpha = gg / norm + 0.5
            else:  # the exact centre of a head-on view (zero gradient)
                alpha = 1.0 if gg >= 0.0 else 0.0
            if alpha <= 0.0:
                continue
            if alpha > 1.0:
                alpha = 1.0
            # hit point P = s d, s = (d·c - sqrt(g)) / |d|^2 (the limb for edge pixels that just miss)
            s_hit = (dc - math.sqrt(max(gg, 0.0))) / dd
            dl = duu * lx + dl_row
            n_dot_l = min(max((s_hit * dl - cl) * inv_radius, 0.0), 1.0)
            shade = ambient + (1.0 - ambient) * n_dot_l
            # the colour is quantised first (as a uint8 image would be), then blended, rounded
            cb = float(min(np.uint16(shade * b + 0.5), 255))
            cg = float(min(np.uint16(shade * g + 0.5), 255))
            cr = float(min(np.uint16(shade * r + 0.5), 255))
            pb, pg, pr = out[v, u, 0], out[v, u, 1], out[v, u, 2]
            qb = np.uint8(pb + (cb - pb) * alpha + 0.5)
            qg = np.uint8(pg + (cg - pg) * alpha + 0.5)
            qr = np.uint8(pr + (cr - pr) * alpha + 0.5)
            if qb != pb or qg != pg or qr != pr:
                out[v, u, 0], out[v, u, 1], out[v, u, 2] = qb, qg, qr
                changed[row, u // block] = 1
