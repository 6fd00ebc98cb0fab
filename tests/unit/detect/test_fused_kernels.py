"""The one-call kernels give exactly what the calls they fuse give: `fusion.kernels.rim_match`
(`rim_costs` then `pick_minimum`, and `_membership`'s one-box path against several boxes holding
the same box twice) and `detect.kernels.ball_fit` (`ball_geometry` then `disk_support`)."""

from __future__ import annotations

import cv2
import numpy as np

from service.detect import kernels as detect_kernels
from service.detect.classes import ColourClass
from service.fusion import kernels as fusion_kernels
from service.fusion.estimate import _lut_array


def _views(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (5, 5), 2)
    for cx, cy, r in ((60, 50, 18), (120, 80, 11)):
        cv2.circle(left, (cx, cy), r, (20, 120, 235), -1)
    right = np.roll(left, -7, axis=1)
    return cv2.cvtColor(left, cv2.COLOR_BGR2HSV), cv2.cvtColor(right, cv2.COLOR_BGR2HSV)


def test_rim_match_is_pick_minimum_of_rim_costs():
    one = ColourClass(label="o", hsv_ranges=(((4, 140, 50), (24, 255, 255)),))
    twice = ColourClass(label="t", hsv_ranges=(((4, 140, 50), (24, 255, 255)),) * 2)
    wrap = ColourClass(label="w", hsv_ranges=(((170, 90, 40), (10, 255, 255)), ((4, 140, 50), (24, 255, 255))))
    found = 0
    for seed in range(6):
        left, right = _views(seed)
        for roi in ((29, 29, 92, 72), (40, 66, 134, 95), (10, 5, 150, 110)):
            x0, y0, x1, y1 = roi
            for d_lo, d_hi in ((0, 30), (3, 12), (5, 8)):
                d_hi = min(d_hi, x0 + 1)
                got = {}
                for klass in (one, twice, wrap):
                    luts = _lut_array(klass)
                    costs = fusion_kernels.rim_costs(left, right, luts, y0, y1, x0, x1, d_lo, d_hi)
                    expected = fusion_kernels.pick_minimum(costs)
                    match = fusion_kernels.rim_match(left, right, luts, y0, y1, x0, x1, d_lo, d_hi)
                    np.testing.assert_array_equal(np.array(match), np.array(expected))
                    got[klass.label] = costs
                np.testing.assert_array_equal(got["o"], got["t"])  # the one-box path = the max of two equal boxes
                found += np.isfinite(expected[0])
    assert found >= 10


def test_ball_fit_is_ball_geometry_then_disk_support():
    rng = np.random.default_rng(5)
    compared = 0
    for _ in range(40):
        blob_img = np.zeros((120, 160), np.uint8)
        cx, cy, r = (float(rng.uniform(-10, 170)), float(rng.uniform(-10, 130)), float(rng.uniform(4, 40)))
        cv2.circle(blob_img, (int(cx), int(cy)), int(r), 255, -1)
        if rng.random() < 0.5:
            cv2.circle(blob_img, (int(cx + r), int(cy)), int(r * 0.7), 255, -1)  # two touching
        contours, _ = cv2.findContours(blob_img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for contour in contours:
            x, y, w, h = cv2.boundingRect(contour)
            blob = np.zeros((h, w), np.uint8)
            cv2.drawContours(blob, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
            pts = np.ascontiguousarray(contour.reshape(-1, 2), dtype=np.int32)
            area, mx, my = float(cv2.countNonZero(blob)), float(pts[:, 0].mean()), float(pts[:, 1].mean())
            u, v, rr, _ = detect_kernels.ball_geometry(pts, area, mx, my, 160, 120)
            expected = detect_kernels.disk_support(blob, x, y, u, v, rr, 160, 120)
            got = detect_kernels.ball_fit(pts, blob, x, y, area, mx, my, 160, 120)
            assert got[:3] == (u, v, rr)
            assert got[3:9] == expected[:6]
            np.testing.assert_array_equal(got[9], expected[6])
            compared += 1
    assert compared >= 30


def test_contour_moments_and_ball_blob_equal_opencv():
    """`kernels.contour_moments` is cv2.moments' m00, m10, m01 bit for bit (speckles with m00 = 0
    too), and `kernels.ball_blob` is countNonZero, the centroid and `ball_fit`."""
    rng = np.random.default_rng(9)
    compared = zero = 0
    for _ in range(300):
        img = np.zeros((120, 160), np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            c = (int(rng.integers(-20, 180)), int(rng.integers(-20, 140)))
            axes = (int(rng.integers(0, 40)), int(rng.integers(0, 40)))
            cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
        img[rng.random(img.shape) < 0.02] = 255
        contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for contour in contours:
            pts = np.ascontiguousarray(contour.reshape(-1, 2), dtype=np.int32)
            m = cv2.moments(contour)
            assert detect_kernels.contour_moments(pts) == (m["m00"], m["m10"], m["m01"])
            zero += m["m00"] == 0
            x, y, w, h = cv2.boundingRect(contour)
            blob = np.zeros((h, w), np.uint8)
            cv2.drawContours(blob, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
            if m["m00"] > 0:
                mx, my = m["m10"] / m["m00"], m["m01"] / m["m00"]
            else:
                mx, my = float(pts[:, 0].mean()), float(pts[:, 1].mean())
            n_px = cv2.countNonZero(blob)
            expected = detect_kernels.ball_fit(pts, blob, x, y, float(n_px), mx, my, 160, 120)
            got = detect_kernels.ball_blob(pts, blob, x, y, 160, 120)
            assert got[0] == n_px and got[1:10] == expected[:9]
            np.testing.assert_array_equal(got[10], expected[9])
            compared += 1
    assert compared >= 1000 and zero >= 50
