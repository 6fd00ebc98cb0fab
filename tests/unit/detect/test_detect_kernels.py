"""The colour detector's compiled ball kernels (service/detect/kernels.py) and its bbox-only
morphology against the pure-numpy code they replaced (tests/oracles/detect_reference.py).

Scenes: rendered rigs (tests/support/daemon_scenes.py: three heights/pitches/focal lengths, carpet and
wood floors) with single balls anywhere in view (also cut by the image border), two balls
touching or hiding each other, and painted specular highlights (desaturated holes the closing
must bridge); and drawn discs of radius 3–60 px on textured backgrounds, JPEG-degraded.

Tolerances: the kernels sum in plain loops (numpy: pairwise sums and BLAS dots) and take
sqrt(dx² + dy²) where numpy took hypot, so centres and radii differ by rounding only: ~1e-13 px
for coordinates below 320 px. We allow 1e-9 px (and 1e-12 for fills), far below anything that
matters (0.01 px) yet far above rounding; bboxes, masks, contours and counts must be identical.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.detect import colour as detect
from service.detect import kernels
from service.detect.classes import ColourClass, colour_mask
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.sim.scene_renderer import sphere_bbox
from service.sim.textures import procedural_texture
from tests.oracles import detect_reference as ref
from tests.support import daemon_scenes as scenes

TOL_PX = 1e-9
WIDTH, HEIGHT = scenes.WIDTH, scenes.HEIGHT


def _highlight(image: np.ndarray, u: float, v: float, r: float, rng: np.random.Generator) -> None:
    """Paint a specular highlight (white, desaturated: a hole in the HSV mask) on a ball's lit side."""
    a = rng.uniform(0, 2 * math.pi)
    hu, hv = u + 0.45 * r * math.cos(a), v - 0.45 * abs(r * math.sin(a))
    sigma = max(0.8, rng.uniform(0.08, 0.18) * r)
    reach = 4 * sigma
    x0, x1 = max(0, int(hu - reach)), min(image.shape[1], int(hu + reach) + 2)
    y0, y1 = max(0, int(hv - reach)), min(image.shape[0], int(hv + reach) + 2)
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    w = np.exp(-((xx - hu) ** 2 + (yy - hv) ** 2) / (2 * sigma * sigma))[..., None]
    roi = image[y0:y1, x0:x1]
    roi[:] = np.clip(roi * (1 - 0.9 * w) + 250.0 * 0.9 * w, 0, 255).astype(np.uint8)


def _rendered_scenes():
    """(image, kind) of rendered rigs: single balls anywhere (border cuts included), touching and
    occluding pairs, highlights."""
    out = []
    rng = np.random.default_rng(2024)
    for index in range(len(scenes.RIGS)):
        for floor in ("carpet", "wood"):
            setup = scenes.rig(index, floor)
            cam = setup["left"]
            renderer = setup["renderers"][0]
            for k in range(7):
                d = rng.uniform(60.0, 350.0)
                bearing = rng.uniform(-0.75, 0.75)  # beyond the view's half-angle too: cut by the border
                centre = np.array([d * math.sin(bearing), d * math.cos(bearing), scenes.RADIUS_CM])
                centres = [centre]
                kind = "single"
                if k % 3 == 1:  # a second ball touching it or partly behind it
                    gap = rng.uniform(-0.6, 0.05) * scenes.RADIUS_CM
                    side = rng.uniform(-1.0, 1.0)
                    offset = np.array([side, math.sqrt(max(0.0, 1 - side * side)), 0.0])
                    centres.append(centre + (2 * scenes.RADIUS_CM + gap) * offset)
                    kind = "pair"
                spheres = [render.Sphere(c, scenes.RADIUS_CM, colour_bgr=scenes.BALL_BGR) for c in centres]
                image = renderer.render(spheres)
                if k % 3 == 2:
                    u, v, _ = cam.project(centre[None])
                    box = sphere_bbox(cam, centre, scenes.RADIUS_CM)
                    if box is not None:
                        _highlight(image, float(u[0]), float(v[0]), 0.25 * (box[1] - box[0] + box[3] - box[2]), rng)
                        kind = "highlight"
                out.append((degrade_webcam(image, rng=rng, blur_sigma=0.0), kind))
    return out


def _drawn_scenes():
    """(image, kind) of anti-aliased discs (radius 3–60 px) on a textured floor, JPEG-degraded:
    single, cut by the border, touching pairs, with highlight holes."""
    out = []
    rng = np.random.default_rng(77)
    floor = procedural_texture((HEIGHT, WIDTH), seed=3, kind="carpet", colour_bgr=(120, 120, 110), contrast=0.5)
    s = 4  # drawn at 4× and averaged down: partial pixels on the rim like a camera's
    for i in range(48):
        kind = ("single", "border", "pair", "highlight")[i % 4]
        big = cv2.resize(floor, (WIDTH * s, HEIGHT * s), interpolation=cv2.INTER_NEAREST).astype(np.float32)
        r = float(rng.choice([3.0, 4.5, 7.0, 12.0, 20.0, 33.0, 47.0, 60.0]))
        if kind == "border":
            u = float(rng.choice([rng.uniform(-0.5 * r, 0.6 * r), rng.uniform(WIDTH - 0.6 * r, WIDTH + 0.5 * r)]))
            v = rng.uniform(r, HEIGHT - r)
        else:
            u, v = rng.uniform(r + 2, WIDTH - r - 2), rng.uniform(r + 2, HEIGHT - r - 2)
        discs = [(u, v, r)]
        if kind == "pair":
            r2 = r * rng.uniform(0.6, 1.0)
            a = rng.uniform(0, 2 * math.pi)
            dist = (r + r2) * rng.uniform(0.7, 1.02)
            discs.append((u + dist * math.cos(a), v + dist * math.sin(a), r2))
        for cu, cv_, cr in discs:
            x0, x1 = max(0, int((cu - cr - 1) * s)), min(WIDTH * s, int((cu + cr + 2) * s))
            y0, y1 = max(0, int((cv_ - cr - 1) * s)), min(HEIGHT * s, int((cv_ + cr + 2) * s))
            if x1 <= x0 or y1 <= y0:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1]
            inside = ((xx + 0.5) / s - 0.5 - cu) ** 2 + ((yy + 0.5) / s - 0.5 - cv_) ** 2 <= cr * cr
            shade = 0.55 + 0.45 * np.clip(1.0 - ((yy + 0.5) / s - 0.5 - cv_ + cr) / (2 * cr), 0, 1)  # dark underside
            colour = np.array(scenes.BALL_BGR, np.float32)[None, None, :] * shade[..., None]
            big[y0:y1, x0:x1] = np.where(inside[..., None], colour, big[y0:y1, x0:x1])
        image = cv2.resize(big, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA).clip(0, 255).astype(np.uint8)
        if kind == "highlight":
            _highlight(image, u, v, r, rng)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        out.append((cv2.imdecode(jpeg, cv2.IMREAD_COLOR), kind))
    return out


@pytest.fixture(scope="module")
def scenes_all():
    return _rendered_scenes() + _drawn_scenes()


def _blobs(image: np.ndarray, klass=scenes.BALL_CLASS):
    """The candidate blobs detect_colour examines: (contour, bool blob, x, y)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    out = []
    for contour in detect._window_contours(hsv, klass, (0, 0, hsv.shape[1], hsv.shape[0])):
        if cv2.contourArea(contour) + 0.5 * len(contour) < klass.min_area_px:
            continue
        x, y, w, h = cv2.boundingRect(contour)
        blob = np.zeros((h, w), np.uint8)
        cv2.drawContours(blob, [contour], -1, 255, thickness=cv2.FILLED, offset=(-x, -y))
        out.append((contour, blob.astype(bool), x, y))
    return out


def test_scenes_cover_the_hard_cases(scenes_all):
    """The comparisons below see border cuts, RANSAC splits and highlight holes, not just easy balls."""
    n_border = n_split = n_holes = 0
    for image, kind in scenes_all:
        for contour, blob, x, y in _blobs(image):
            h, w = blob.shape
            n_border += x == 0 or y == 0 or x + w == WIDTH or y + h == HEIGHT
            u, v, r = ref._ball_geometry(contour, float(blob.sum()), WIDTH, HEIGHT)
            fill, _, mask = ref._disk_support(blob, x, y, u, v, r, WIDTH, HEIGHT)
            n_split += not (fill >= 0.85 and mask.sum() >= 0.9 * blob.sum())
        if kind == "highlight":
            hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
            raw = colour_mask(hsv, scenes.BALL_CLASS)
            filled = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
            n_holes += int((filled > raw).sum() > 0)
    assert n_border >= 8 and n_split >= 12 and n_holes >= 10, (n_border, n_split, n_holes)


def _hsv_of(mask: np.ndarray) -> np.ndarray:
    """An HSV view whose ball-class mask is ``mask``: orange (H 14, S 230, V 230) where set, grey elsewhere."""
    return np.where(mask[..., None] > 0, np.uint8([14, 230, 230]), np.uint8([0, 0, 120])).astype(np.uint8)


def test_window_contours_equal_whole_image_morphology(scenes_all):
    rng = np.random.default_rng(5)
    masks = [colour_mask(cv2.cvtColor(image, cv2.COLOR_BGR2HSV), scenes.BALL_CLASS) for image, _ in scenes_all]
    # and salt-and-pepper masks touching every border, and empty / full ones
    for p in (0.01, 0.2, 0.6):
        masks.append(np.where(rng.random((HEIGHT, WIDTH)) < p, 255, 0).astype(np.uint8))
    masks += [np.zeros((HEIGHT, WIDTH), np.uint8), np.full((HEIGHT, WIDTH), 255, np.uint8)]
    for mask in masks:
        whole = cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, ref._KERNEL3), cv2.MORPH_CLOSE, ref._KERNEL3)
        expected, _ = cv2.findContours(whole, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        hsv = _hsv_of(mask)
        assert np.array_equal(colour_mask(hsv, scenes.BALL_CLASS), mask)
        got = detect._window_contours(hsv, scenes.BALL_CLASS, (0, 0, WIDTH, HEIGHT))
        assert len(got) == len(expected)
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)


def test_fit_circle_equals_the_reference():
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(0, 400))
        r = rng.uniform(1.0, 120.0)
        a = rng.uniform(0, 2 * math.pi) + np.linspace(0, rng.uniform(0.3, 2 * math.pi), n)
        pts = np.column_stack([rng.uniform(0, 320) + r * np.cos(a), rng.uniform(0, 240) + r * np.sin(a)])
        pts += rng.normal(0, rng.uniform(0, 1.5), pts.shape)
        if rng.random() < 0.3:
            pts = np.round(pts).astype(np.int32)  # contour pixels
        expected, got = ref.fit_circle(pts), detect.fit_circle(pts)
        assert (expected is None) == (got is None)
        if expected is not None:
            np.testing.assert_allclose(got, expected, rtol=0, atol=TOL_PX * max(1.0, expected[2] / 100.0))
    # degenerate: too few, all on one line, all one point
    for pts in (np.zeros((4, 2)), np.column_stack([np.arange(10.0), 2 * np.arange(10.0)]), np.ones((9, 2))):
        assert ref.fit_circle(pts) is None and detect.fit_circle(pts) is None


def test_ball_geometry_and_disk_support_equal_the_reference(scenes_all):
    rng = np.random.default_rng(3)
    n = 0
    for image, _ in scenes_all:
        for contour, blob, x, y in _blobs(image):
            area = float(blob.sum())
            expected = ref._ball_geometry(contour, area, WIDTH, HEIGHT)
            got = detect._ball_geometry(contour, area, WIDTH, HEIGHT)
            np.testing.assert_allclose(got, expected, rtol=0, atol=TOL_PX)
            # the fitted circle, and circles shifted off the blob, partly or wholly out of the image
            circles = [expected] + [
                (
                    expected[0] + rng.normal(0, 0.6 * expected[2]),
                    expected[1] + rng.normal(0, 0.6 * expected[2]),
                    expected[2] * rng.uniform(0.3, 1.6),
                )
                for _ in range(3)
            ]
            circles.append((-3.0 - expected[2], expected[1], expected[2]))
            for cx, cy, r in circles:
                f0, bb0, m0 = ref._disk_support(blob, x, y, cx, cy, r, WIDTH, HEIGHT)
                f1, bb1, m1 = detect._disk_support(blob, x, y, cx, cy, r, WIDTH, HEIGHT)
                assert bb1 == bb0 and m1.dtype == np.bool_
                np.testing.assert_array_equal(m1, m0)
                assert abs(f1 - f0) <= 1e-12
                n += 1
    assert n > 300


def test_ransac_circles_equal_the_reference(scenes_all):
    cases = []
    for image, _ in scenes_all:
        for contour, blob, x, y in _blobs(image):
            pts = contour.reshape(-1, 2)
            inner = pts[(pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < WIDTH - 1) & (pts[:, 1] < HEIGHT - 1)]
            cases.append((inner, 0.75 * max(blob.shape), len(pts)))
    # and noisy multi-arc point sets (up to four circles, with clutter)
    rng = np.random.default_rng(9)
    for i in range(40):
        parts = []
        for _ in range(int(rng.integers(1, 5))):
            r = rng.uniform(4, 60)
            a = np.linspace(rng.uniform(0, 6.3), rng.uniform(7, 12.6), int(2 * math.pi * r))
            parts.append(np.column_stack([rng.uniform(60, 260) + r * np.cos(a), rng.uniform(60, 180) + r * np.sin(a)]))
        parts.append(rng.uniform(0, 300, (int(rng.integers(0, 40)), 2)))
        pts = np.concatenate(parts) + rng.normal(0, 0.3, (sum(len(p) for p in parts), 2))
        cases.append((pts, 90.0, i))
    n_circles = 0
    for pts, r_max, seed in cases:
        expected = ref._ransac_circles(pts, r_min=3.0, r_max=r_max, max_count=4, rng=np.random.default_rng(seed))
        got = detect._ransac_circles(pts, r_min=3.0, r_max=r_max, max_count=4, rng=np.random.default_rng(seed))
        assert len(got) == len(expected)
        for (cx, cy, r, inl), (ex, ey, er, einl) in zip(got, expected):
            np.testing.assert_allclose((cx, cy, r), (ex, ey, er), rtol=0, atol=TOL_PX)
            np.testing.assert_array_equal(inl, einl)
        n_circles += len(got)
    assert n_circles > 100


def test_detect_colour_equals_the_reference(scenes_all):
    n_dets = 0
    for image, _ in scenes_all:
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        for klass in (
            scenes.BALL_CLASS,
            ColourClass(label="blob", hsv_ranges=scenes.BALL_CLASS.hsv_ranges, kind="blob"),
        ):
            expected = ref.detect_colour(image, [klass], hsv=hsv)
            got = detect.detect_colour(image, [klass], hsv=hsv)
            assert len(got) == len(expected)
            for a, b in zip(got, expected):
                assert a.label == b.label and a.bbox == b.bbox
                np.testing.assert_allclose(
                    (a.u, a.v, a.contact_v, a.score), (b.u, b.v, b.contact_v, b.score), rtol=0, atol=TOL_PX
                )
                np.testing.assert_array_equal(a.mask, b.mask)
                n_dets += 1
    assert n_dets > 150


def test_warm_kernels_finds_its_two_discs():
    dets = detect.warm_kernels()
    assert len(dets) == 2
    assert sorted(round(d.u) for d in dets) == [30, 52]
    assert all(abs(d.contact_v - d.v - 15.0) < 0.6 for d in dets)


def test_kernels_take_contour_and_mask_types_as_given():
    # the kernels see int32 contours and uint8 masks; a bool mask gives the same result
    blob = np.zeros((20, 20), np.uint8)
    cv2.circle(blob, (10, 10), 8, 255, -1)
    a = kernels.disk_support(blob, 5, 5, 15.0, 15.0, 8.0, WIDTH, HEIGHT)
    b = detect._disk_support(blob.astype(bool), 5, 5, 15.0, 15.0, 8.0, WIDTH, HEIGHT)
    assert a[1] / a[0] == b[0] and a[2:6] == b[1]
    np.testing.assert_array_equal(a[6], b[2])


@pytest.mark.parametrize("points", [np.zeros(10), np.zeros((10, 3)), np.zeros((2, 5, 2))])
def test_fit_circle_refuses_points_that_are_not_n_by_2(points):
    with pytest.raises(ValueError, match="N×2"):
        detect.fit_circle(points)


def test_seeded_rng_draws_as_default_rng():
    """The RANSAC split's generator (`colour._seeded_rng`, a cached state) draws what
    ``np.random.default_rng(seed)`` draws, seed after seed and again."""
    for seed in (12, 480, 12, 7, 480):
        expected, got = np.random.default_rng(seed), detect._seeded_rng(seed)
        for n in (160, 97, 12):
            np.testing.assert_array_equal(got.integers(0, n, size=(64, 3)), expected.integers(0, n, size=(64, 3)))


def test_window_contours_equal_the_masks_contours(scenes_all):
    """`colour._window_contours` gives the contours of the three calls it replaced (the oracle's
    `_blob_contours` of `colour_mask` of the window), point for point, on the rendered ball scenes
    in windows of every kind (whole, around, cut, empty)."""
    for image, _ in scenes_all:
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        h, w = hsv.shape[:2]
        for window in ((0, 0, w, h), (w // 4, h // 4, 3 * w // 4, 3 * h // 4), (0, 0, w // 2, h), (w - 3, 0, w, 4)):
            x0, y0, x1, y1 = window
            expected = ref._blob_contours(colour_mask(hsv[y0:y1, x0:x1], scenes.BALL_CLASS), origin=(x0, y0))
            got = detect._window_contours(hsv, scenes.BALL_CLASS, window)
            assert len(got) == len(expected)
            for a, b in zip(got, expected):
                np.testing.assert_array_equal(a, b)
