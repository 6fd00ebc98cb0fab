"""The rows' misalignment costs as `service.stereo.kernels._row_offset_costs` computed them before
its windows were summed side by side: one right window after the other (the oracle its bits are
checked against, tests/unit/stereo/test_kernels_exact.py)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def row_offset_costs_reference(left, right, cys, cxs, ds, half, radius, out):
    """Zero-mean SAD of left windows against right windows ``dy`` rows off (dy = -radius..radius).

    Block i is centred at (cys[i], cxs[i]) in the left view with disparity ds[i] (px, integer);
    each right window is taken at columns x - d + (-1, 0, 1) and the lowest of the three kept
    (the disparity may be a pixel off). Means are removed per window, so a gain or offset
    between the cameras does not bias the rows. ``out[i, k]``: cost at dy = k - radius; +inf
    where a window leaves the image.
    """
    height, width = left.shape
    side = 2 * half + 1
    area = side * side
    for i in range(cys.size):
        cy = cys[i]
        cx = cxs[i]
        xr0 = cx - ds[i]
        lsum = 0.0
        for y in range(cy - half, cy + half + 1):
            for x in range(cx - half, cx + half + 1):
                lsum += left[y, x]
        lmean = lsum / area
        for k in range(2 * radius + 1):
            dy = k - radius
            best = np.inf
            for dd in range(-1, 2):
                xr = xr0 + dd
                if cy + dy - half < 0 or cy + dy + half >= height or xr - half < 0 or xr + half >= width:
                    continue
                rsum = 0.0
                for y in range(cy + dy - half, cy + dy + half + 1):
                    for x in range(xr - half, xr + half + 1):
                        rsum += right[y, x]
                rmean = rsum / area
                total = 0.0
                for j in range(side):
                    for q in range(side):
                        a = left[cy - half + j, cx - half + q] - lmean
                        b = right[cy + dy - half + j, xr - half + q] - rmean
                        total += abs(a - b)
                best = min(best, total)
            out[i, k] = best
