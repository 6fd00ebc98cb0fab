"""Renderer geometry: every measurement in the rendered images is checked against projection."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.sim.degrade import FastDegrader, StreamDegrader, degrade_webcam
from service.sim.render import Floor, Ribbon, Sphere, board_facing, contact_shadow, render, render_float, stereo_rig
from service.sim.scene_renderer import SceneRenderer, sphere_bbox

F_PX = 586.491
BASELINE = 16.0

# poses spanning the brief: heights 40-60 cm, pitch 15-25 deg, yaw/roll +-2 deg
POSES = [
    dict(camera_height_cm=50.0, pitch_deg=20.0, yaw_deg=0.0, roll_deg=0.0),
    dict(camera_height_cm=40.0, pitch_deg=15.0, yaw_deg=2.0, roll_deg=-2.0),
    dict(camera_height_cm=60.0, pitch_deg=25.0, yaw_deg=-2.0, roll_deg=2.0),
    dict(camera_height_cm=45.0, pitch_deg=22.5, yaw_deg=1.3, roll_deg=1.7),
    dict(camera_height_cm=55.0, pitch_deg=17.0, yaw_deg=-0.7, roll_deg=-1.1),
]

SCALE2 = dict(start_cm=65.0, width_cm=15.0, first="white", stripes_cm=[5.0] * 27 + [10.0] * 10 + [20.0] * 6)


def _rig(pose, **kw):
    return stereo_rig(f_px=F_PX, baseline_cm=BASELINE, **pose, **kw)


# ------------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("pose", POSES)
def test_project_and_rays_round_trip(pose):
    left, right = _rig(pose)
    rng = np.random.default_rng(1)
    for cam in (left, right):
        u = rng.uniform(-0.5, cam.width - 0.5, 200)
        v = rng.uniform(-0.5, cam.height - 0.5, 200)
        depth = rng.uniform(30.0, 900.0, 200)
        dirs = cam.pixel_rays(u, v)
        assert np.allclose(np.linalg.norm(dirs, axis=-1), 1.0)
        # walk along the ray to a known depth, project back
        z_per_t = dirs @ cam.world_to_camera[2]
        pts = cam.position_cm + (depth / z_per_t)[:, None] * dirs
        pu, pv, pz = cam.project(pts)
        assert np.allclose(pu, u, atol=1e-9) and np.allclose(pv, v, atol=1e-9)
        assert np.allclose(pz, depth, rtol=1e-12)
    # the full ray grid agrees with pixel_rays at pixel centres and sub-pixel offsets
    grid = left.rays(supersample=2)
    assert grid.shape == (2 * left.height, 2 * left.width, 3)
    assert np.allclose(grid[2 * 7 + 1, 2 * 11], left.pixel_rays(11 - 0.25, 7 + 0.25))


@pytest.mark.parametrize("pose", POSES)
def test_stereo_rig_layout(pose):
    left, right = _rig(pose)
    h = pose["camera_height_cm"]
    assert np.allclose(left.position_cm, [0, 0, h])
    assert math.isclose(np.linalg.norm(right.position_cm - left.position_cm), BASELINE)
    # the right camera is along the shared camera x axis; same orientation
    assert np.allclose(left.to_camera(right.position_cm), [BASELINE, 0, 0])
    assert np.allclose(left.world_to_camera, right.world_to_camera)
    # optical axis: pitched down by pitch, heading rotated by yaw (positive = towards -X)
    axis = left.camera_to_world[:, 2]
    p, y = math.radians(pose["pitch_deg"]), math.radians(pose["yaw_deg"])
    assert np.allclose(axis, [-math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), -math.sin(p)])
    # default principal point, and a point at depth z: same row, disparity f*B/z
    assert (left.cx, left.cy) == ((left.width - 1) / 2, (left.height - 1) / 2)
    rng = np.random.default_rng(2)
    pc = np.column_stack([rng.uniform(-50, 50, 50), rng.uniform(-30, 30, 50), rng.uniform(50, 500, 50)])
    pw = pc @ left.world_to_camera + left.position_cm
    ul, vl, zl = left.project(pw)
    ur, vr, zr = right.project(pw)
    assert np.allclose(vl, vr, atol=1e-9) and np.allclose(zl, zr)
    assert np.allclose(ul - ur, F_PX * BASELINE / zl, atol=1e-9)


def test_roll_rotates_the_horizon():
    # a floor line far ahead tilts by the roll angle in the image (positive roll: content rotates CCW)
    left, _ = stereo_rig(f_px=F_PX, baseline_cm=BASELINE, pitch_deg=20.0, roll_deg=2.0)
    u, v, _ = left.project(np.array([[-50.0, 200.0, 0.0], [50.0, 200.0, 0.0]]))
    slope_deg = math.degrees(math.atan2(v[1] - v[0], u[1] - u[0]))
    assert -2.3 < slope_deg < -1.7


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="baseline_cm"):
        stereo_rig(f_px=F_PX, baseline_cm=0.0)
    with pytest.raises(ValueError, match="pitch_deg"):
        stereo_rig(f_px=F_PX, baseline_cm=BASELINE, pitch_deg=95.0)
    with pytest.raises(ValueError, match="supersample"):
        left, _ = _rig(POSES[0])
        render(left, [], supersample=0)
    with pytest.raises(ValueError, match="first"):
        Ribbon(start_cm=65, width_cm=10, first="grey", stripes_cm=[5])
    with pytest.raises(ValueError, match="stripes_cm"):
        Ribbon(start_cm=65, width_cm=10, first="white", stripes_cm=[])
    with pytest.raises(ValueError, match="uint8"):
        degrade_webcam(np.zeros((10, 10, 3), np.float32), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="jpeg_quality"):
        degrade_webcam(np.zeros((10, 10, 3), np.uint8), rng=np.random.default_rng(0), jpeg_quality=0)


# ------------------------------------------------------------------------------- boards


def _uniform_board_texture(level: int, mark: bool) -> np.ndarray:
    tex = np.full((400, 400), level, np.uint8)
    if mark:  # a dark disc at the centre: its intensity centroid is the projected board centre
        # centre at texel 199.5 (the middle of 400 texels), 1/16-px fixed point
        cv2.circle(tex, (3192, 3192), 40 * 16, 0, thickness=-1, lineType=cv2.LINE_AA, shift=4)
        tex = cv2.GaussianBlur(tex, (0, 0), 2.0)
    return tex


def _edge_position(profile: np.ndarray, near: float, half: int = 2) -> float:
    """Sub-pixel position of a step edge in ``profile`` near index ``near``.

    Area estimator, exact for a box-filtered step: with plateau levels A (before) and B (after)
    taken at the window ends, edge = (a - 0.5) + sum over the window of (I - B) / (A - B).
    """
    c = int(round(near))
    a, b = c - half, c + half
    A, B = float(profile[a]), float(profile[b])
    fractions = (np.asarray(profile[a : b + 1], dtype=float) - B) / (A - B)
    return a - 0.5 + float(fractions.sum())


@pytest.mark.parametrize("pose, depth", [(POSES[0], 120.0), (POSES[1], 250.0), (POSES[2], 80.0), (POSES[3], 400.0)])
def test_board_disparity_at_edges_and_centre(pose, depth):
    left, right = _rig(pose)
    width_cm = 0.25 * depth  # ~150 px wide at any depth, centred between the two cameras
    board = board_facing(
        left,
        depth,
        (width_cm, 0.25 * depth),
        offset_cm=(BASELINE / 2, 0.0),
        texture=_uniform_board_texture(60, mark=False),
    )
    expected = F_PX * BASELINE / depth
    corners = board.corners_cm()
    edges = {}
    for cam, name in ((left, "left"), (right, "right")):
        u_c, v_c, _ = cam.project(corners)
        row = int(round(v_c.mean()))
        # one row through the board's middle, at 8x8 rays per pixel (1/16 px area quantisation)
        profile = render_float(cam.crop(0, row, cam.width, 1), [board], supersample=8).mean(axis=2)[0]
        edges[name] = []
        for side in ((0, 3), (1, 2)):  # left edge (TL, BL), right edge (TR, BR)
            # predicted: the projected board edge line at this row
            (u0, u1), (v0, v1) = u_c[list(side)], v_c[list(side)]
            predicted = u0 + (row - v0) * (u1 - u0) / (v1 - v0)
            measured = _edge_position(profile, predicted)
            assert abs(measured - predicted) < 0.07, (name, side, measured, predicted)
            edges[name].append(measured)
    disparities = np.subtract(edges["left"], edges["right"])
    assert np.allclose(disparities, expected, atol=0.1), (disparities, expected)

    # centre: the centroid of a dark mark printed at the board centre
    marked = board_facing(
        left,
        depth,
        (width_cm, 0.25 * depth),
        offset_cm=(BASELINE / 2, 0.0),
        texture=_uniform_board_texture(230, mark=True),
    )
    centroids = []
    for cam in (left, right):
        u_p, v_p, _ = cam.project(marked.centre_cm)
        r = int(0.1 * 0.25 * F_PX * 1.6)  # window around the mark (mark radius = 0.1 board width)
        u_i, v_i = int(round(u_p)), int(round(v_p))
        crop = cam.crop(u_i - r, v_i - r, 2 * r + 1, 2 * r + 1)
        win = 230.0 - render_float(crop, [marked], supersample=4).mean(axis=2)
        vv, uu = np.mgrid[v_i - r : v_i + r + 1, u_i - r : u_i + r + 1]
        cu, cv = (win * uu).sum() / win.sum(), (win * vv).sum() / win.sum()
        assert abs(cu - u_p) < 0.05 and abs(cv - v_p) < 0.05, (cu, u_p, cv, v_p)
        centroids.append((cu, cv))
    assert abs((centroids[0][0] - centroids[1][0]) - expected) < 0.05
    assert abs(centroids[0][1] - centroids[1][1]) < 0.05


def test_procedural_board_is_textured_and_seeded():
    left, _ = _rig(POSES[0])
    crop = left.crop(100, 60, 120, 120)  # the board covers it (156 x 156 px)
    a = render(crop, [board_facing(left, 150.0, (40.0, 40.0), seed=3)], supersample=2)
    b = render(crop, [board_facing(left, 150.0, (40.0, 40.0), seed=3)], supersample=2)
    c = render(crop, [board_facing(left, 150.0, (40.0, 40.0), seed=4)], supersample=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    patch = cv2.cvtColor(a[30:90, 30:90], cv2.COLOR_BGR2GRAY).astype(float)
    # enough high-frequency texture for block matching: strong horizontal gradients everywhere
    grad = np.abs(np.diff(patch, axis=1))
    assert patch.std() > 20 and np.percentile(cv2.blur(grad, (7, 7)), 5) > 3


def test_textured_plane_orientation_is_upright():
    # a texture whose top half is dark: rendered facing the camera, the dark half is on top
    left, _ = _rig(dict(camera_height_cm=50.0, pitch_deg=0.0))
    tex = np.full((100, 100), 220, np.uint8)
    tex[:50] = 20
    tex[:, :10] = 120  # and the left strip is mid-grey
    img = render(left, [board_facing(left, 100.0, (40.0, 40.0), texture=tex)], supersample=1)[:, :, 0]
    assert img[70, 160] < 60 and img[170, 160] > 180 and 100 < img[120, 50] < 140


# ------------------------------------------------------------------------------- floor + ribbon


def _predicted_edge_row(cam, ribbon, k, column):
    """Row where stripe boundary k (a straight floor line across the ribbon) crosses ``column``."""
    a = ribbon.edge_points_cm(across_cm=-ribbon.width_cm / 2)[k]
    b = ribbon.edge_points_cm(across_cm=ribbon.width_cm / 2)[k]
    (ua, ub), (va, vb), _ = cam.project(np.array([a, b]))
    return va + (column - ua) * (vb - va) / (ub - ua)


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("ribbon_pose", [dict(), dict(offset_cm=-12.0, yaw_deg=4.0)])
def test_ribbon_stripe_edges_land_on_projected_rows(pose, ribbon_pose):
    left, _ = _rig(pose)
    ribbon = Ribbon.from_spec(SCALE2, **ribbon_pose)
    floor = Floor(seed=5, ribbon=ribbon)
    # render only the columns the ribbon covers (4x4 rays per pixel)
    sides = np.vstack([ribbon.edge_points_cm(across_cm=a) for a in (-ribbon.width_cm / 2, ribbon.width_cm / 2)])
    su, sv, sz = left.project(sides)
    seen = (sz > 0) & (sv > -1) & (sv < left.height)
    u_lo = max(0, int(su[seen].min()) - 3)
    u_hi = min(left.width, int(su[seen].max()) + 4)
    img = np.zeros((left.height, left.width))
    img[:, u_lo:u_hi] = render_float(left.crop(u_lo, 0, u_hi - u_lo, left.height), [floor], supersample=4).mean(axis=2)
    centre = ribbon.edge_points_cm()
    u, v, z = left.project(centre)
    checked = 0
    for k in range(len(centre)):
        if not (3 <= v[k] <= left.height - 4 and 3 <= u[k] <= left.width - 4 and z[k] > 0):
            continue
        column = int(round(u[k]))
        predicted = _predicted_edge_row(left, ribbon, k, column)
        # only where both neighbouring stripes are at least 3 px tall (a clean crossing)
        rows = [_predicted_edge_row(left, ribbon, j, column) for j in (max(k - 1, 0), min(k + 1, len(centre) - 1))]
        if min(abs(predicted - rows[0]), abs(rows[1] - predicted)) < 3.0:
            continue
        measured = _edge_position(img[:, column], predicted)
        assert abs(measured - predicted) < 0.15, (k, measured, predicted)  # 4x4 rays: 1/8 px quantisation
        checked += 1
    assert checked >= 12  # most of the visible boundaries were measured


def test_floor_styles_have_stereo_texture():
    left, _ = _rig(POSES[0])
    for style in ("carpet", "wood"):
        near_rows = left.crop(0, 150, left.width, 80)  # 85-120 cm ahead
        near = cv2.cvtColor(render(near_rows, [Floor(style=style, seed=2)], supersample=2), cv2.COLOR_BGR2GRAY)
        near = near.astype(float)
        grad = np.abs(np.diff(near, axis=1))
        assert near.std() > 8, style
        assert np.median(cv2.blur(grad, (9, 9))) > 2.5, style


# ------------------------------------------------------------------------------- spheres


def _silhouette_ellipse(cam, centre, radius):
    """Area (px²) and centre (u, v) of a sphere's silhouette conic, from the conic matrix."""
    c = cam.to_camera(centre)
    k_inv = np.linalg.inv(np.array([[cam.f_px, 0, cam.cx], [0, cam.f_px, cam.cy], [0, 0, 1.0]]))
    q = k_inv.T @ (np.outer(c, c) - (c @ c - radius**2) * np.eye(3)) @ k_inv  # x^T q x >= 0 inside
    a33 = q[:2, :2]
    centre_uv = -np.linalg.solve(a33, q[:2, 2])
    area = math.pi * abs(np.linalg.det(q)) / np.linalg.det(-a33) ** 1.5
    return area, centre_uv


@pytest.mark.parametrize("pose", POSES[:3])
@pytest.mark.parametrize("where", [(160.0, 120.0, 150.0), (70.0, 150.0, 120.0), (255.0, 50.0, 320.0)])
def test_sphere_silhouette_matches_projection(pose, where):
    left, _ = _rig(pose)
    u, v, depth = where  # the sphere centre projects to (u, v) at this depth (cm)
    ray = left.pixel_rays(u, v)
    centre = left.position_cm + ray * depth / (ray @ left.world_to_camera[2])
    flat = Sphere(centre_cm=centre, radius_cm=10.0, colour_bgr=(30.0, 30.0, 30.0), ambient=1.0)
    area, centre_uv = _silhouette_ellipse(left, centre, 10.0)
    box = sphere_bbox(left, centre, 10.0)
    fast = SceneRenderer(left, [], supersample=1)
    # the ray caster at 4x4 rays per pixel, inside the bounding box plus a margin
    u0, v0 = max(0, int(box[0]) - 6), max(0, int(box[2]) - 6)
    u1, v1 = min(left.width, int(box[1]) + 7), min(left.height, int(box[3]) + 7)
    window = left.crop(u0, v0, u1 - u0, v1 - v0)
    slow = render_float(left, [], supersample=1).mean(axis=2)
    slow[v0:v1, u0:u1] = render_float(window, [flat], supersample=4).mean(axis=2)
    for name, img, sky in (
        ("render", slow, render_float(left, []).mean(axis=2)),
        ("fast", fast.render([flat]).mean(axis=2), fast.background.mean(axis=2)),
    ):
        alpha = np.clip((sky - img) / (sky - 30.0), 0, 1)
        vv, uu = np.mgrid[: left.height, : left.width]
        measured_area = alpha.sum()
        assert abs(measured_area - area) / area < 0.004, (name, measured_area, area)
        cu, cv = (alpha * uu).sum() / measured_area, (alpha * vv).sum() / measured_area
        assert abs(cu - centre_uv[0]) < 0.03 and abs(cv - centre_uv[1]) < 0.03, (name, cu, cv, centre_uv)
        # nothing outside the exact bounding box (one pixel of anti-aliasing allowed)
        inside = (uu >= box[0] - 1) & (uu <= box[1] + 1) & (vv >= box[2] - 1) & (vv <= box[3] + 1)
        assert alpha[~inside].max() < 0.02, name


def test_fast_path_matches_ray_casting_over_the_floor():
    left, _ = _rig(POSES[3])
    floor = Floor(seed=1, ribbon=Ribbon.from_spec(SCALE2))
    balls = [Sphere(centre_cm=[x, y, 10.0], radius_cm=10.0) for x, y in ((-20.0, 110.0), (15.0, 180.0), (22.0, 175.0))]
    slow = render(left, [floor, *balls], supersample=2).astype(float)
    fast = SceneRenderer(left, [floor], supersample=2).render(balls).astype(float)
    diff = np.abs(slow - fast).max(axis=2)
    # identical away from the silhouettes; near edges differ by a fraction of the contrast
    assert np.percentile(diff, 99) < 12 and np.median(diff) < 1


def test_ball_colour_is_found_by_an_hsv_threshold():
    left, _ = _rig(POSES[0])
    floor = Floor(seed=3, ribbon=Ribbon.from_spec(SCALE2))
    balls = [
        Sphere(centre_cm=[-30.0, 140.0, 10.0], radius_cm=10.0),
        Sphere(centre_cm=[25.0, 230.0, 10.0], radius_cm=10.0),
    ]
    renderer = SceneRenderer(left, [floor], supersample=2, blur_sigma=0.7)
    img = degrade_webcam(renderer.render(balls), rng=np.random.default_rng(0), blur_sigma=0.0)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    found = cv2.inRange(hsv, (5, 120, 80), (22, 255, 255)) > 0
    truth = np.zeros_like(found)
    for b in balls:
        flat = Sphere(centre_cm=b.centre_cm, radius_cm=10.0, colour_bgr=(0, 0, 0), ambient=1.0)
        truth |= SceneRenderer(left, [], supersample=1).render([flat])[:, :, 0] < 100
    iou = (found & truth).sum() / (found | truth).sum()
    assert iou > 0.93, iou


# ------------------------------------------------------------------------------- degradation


def _mid_grey(shape=(240, 320, 3)):
    return np.full(shape, 128, np.uint8)


def test_degrade_keeps_shape_dtype_and_is_seeded():
    left, _ = _rig(POSES[0])
    img = render(left, [Floor(seed=0, ribbon=Ribbon.from_spec(SCALE2))], supersample=1)
    a = degrade_webcam(img, rng=np.random.default_rng(7))
    b = degrade_webcam(img, rng=np.random.default_rng(7))
    c = degrade_webcam(img, rng=np.random.default_rng(8))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    grey = degrade_webcam(img[:, :, 0], rng=np.random.default_rng(0))
    assert grey.shape == img.shape[:2] and grey.dtype == np.uint8
    # beyond the optical blur, noise (sigma 2: mean |n| = 1.6) and JPEG change it by a few levels
    blurred = cv2.GaussianBlur(img, (0, 0), 0.7, borderType=cv2.BORDER_REFLECT).astype(float)
    diff = np.abs(a.astype(float) - blurred).mean()
    assert 1.6 < diff < 4.0, diff


@pytest.mark.parametrize("sigma", [1.0, 2.0, 5.0])
def test_noise_magnitude(sigma):
    out = degrade_webcam(
        _mid_grey(), rng=np.random.default_rng(0), noise_sigma=sigma, blur_sigma=0.0, jpeg_quality=None
    )
    assert abs((out.astype(float) - 128).std() - sigma) < 0.05 * sigma + 0.05
    fast = FastDegrader((240, 320, 3), seed=0, noise_sigma=sigma, blur_sigma=0.0, jpeg_quality=None)
    out = fast(_mid_grey(), np.random.default_rng(1))
    assert abs((out.astype(float) - 128).std() - sigma) < 0.05 * sigma + 0.05


@pytest.mark.parametrize("pose", POSES[:3])
def test_stream_degrader_reencodes_only_the_changed_blocks(pose):
    """Outside the balls' and shadows' macroblocks a frame is one of the degraded backgrounds;
    inside, the fresh pixels with noise and JPEG: as close to the clean frame as a whole-frame
    `degrade_webcam` is, and block for block like a whole-frame encoding of the same pixels."""
    left, _ = _rig(pose)
    floor = Floor(seed=3, ribbon=Ribbon.from_spec(SCALE2))
    renderer = SceneRenderer(left, [floor], supersample=1, blur_sigma=0.7, contact_shadows=0.4)
    stream = StreamDegrader(renderer.background, seed=1, noise_sigma=2.0, jpeg_quality=75)
    rng = np.random.default_rng(5)
    for k, (x, y) in enumerate([(-20.0, 120.0), (25.0, 160.0), (0.0, 100.0)]):
        balls = [
            Sphere(centre_cm=(x, y, 10.0), radius_cm=10.0),
            Sphere(centre_cm=(x + 35.0, y + 40.0, 10.0), radius_cm=10.0),
        ]
        clean, regions = renderer.render_regions(balls)
        changed = np.any(clean != renderer.background, axis=2)
        assert np.array_equal(regions, changed.reshape(15, 16, 20, 16).any(axis=(1, 3)))  # exactly the changed blocks
        out = stream(clean, regions, rng)
        assert out.shape == clean.shape and out.dtype == np.uint8
        blocks = np.zeros(clean.shape[:2], bool)
        for u0, v0, u1, v1 in stream._blocks(regions):
            assert u0 % 16 == 0 and v0 % 16 == 0 and (u1 % 16 == 0 or u1 == clean.shape[1])
            blocks[v0:v1, u0:u1] = True
        assert blocks[changed].all()  # every changed pixel is re-encoded
        rest = ~blocks
        assert any(np.array_equal(out[rest], bank[rest]) for bank in stream._bank)
        whole = degrade_webcam(clean, rng=np.random.default_rng(k), noise_sigma=2.0, blur_sigma=0.0, jpeg_quality=75)
        err_stream = np.abs(out[blocks].astype(float) - clean[blocks]).mean()
        err_whole = np.abs(whole[blocks].astype(float) - clean[blocks]).mean()
        assert abs(err_stream - err_whole) < 0.25 * err_whole, (err_stream, err_whole)
        # the same noisy pixels encoded as one whole frame: the same blocks (JPEG quantises each
        # block on its own), up to the decoder's chroma upsampling at the patches' borders
        out = stream(clean, regions, np.random.default_rng(9))
        replay = np.random.default_rng(9)  # the draws the stream made: background, noise image, offset
        replay.integers(len(stream._bank))
        pick = (int(replay.integers(len(stream._noise._pos))), int(replay.integers(stream._noise._pad)))
        noisy = stream._noisy(clean, replay, 0, 0, clean.shape[1], clean.shape[0], pick)
        ref = cv2.imdecode(cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 75])[1], cv2.IMREAD_COLOR)
        diff = np.abs(out[blocks].astype(float) - ref[blocks])
        assert diff.mean() < 0.3 and np.percentile(diff, 99) <= 3, (diff.mean(), np.percentile(diff, 99))


def test_blur_and_jpeg_magnitude():
    rng = np.random.default_rng(0)
    noise = np.clip(128 + 40 * rng.standard_normal((240, 320, 3)), 0, 255).astype(np.uint8)
    blurred = degrade_webcam(noise, rng=rng, noise_sigma=0.0, blur_sigma=0.7, jpeg_quality=None)
    # white noise through a unit-sum Gaussian: std shrinks by 1 / (2 sqrt(pi) sigma)
    expected = 40.0 / (2 * math.sqrt(math.pi) * 0.7)
    assert abs(blurred.astype(float).std() - expected) / expected < 0.12
    smooth = cv2.GaussianBlur(noise, (0, 0), 4.0)
    jpeg = degrade_webcam(smooth, rng=rng, noise_sigma=0.0, blur_sigma=0.0, jpeg_quality=75)
    err = np.abs(jpeg.astype(float) - smooth)
    assert 0.1 < err.mean() < 3.0
    worse = degrade_webcam(smooth, rng=rng, noise_sigma=0.0, blur_sigma=0.0, jpeg_quality=20)
    assert np.abs(worse.astype(float) - smooth).mean() > err.mean()


@pytest.mark.parametrize("shift", [0.5, -0.3, 1.25])
def test_row_shift_moves_content_down(shift):
    period = 24.0  # rows; a steep sinusoid so that sub-pixel shifts survive 8-bit rounding
    rows = np.arange(240.0)
    wave = np.rint(128 + 100 * np.sin(2 * np.pi * rows / period)).astype(np.uint8)
    image = np.repeat(np.repeat(wave[:, None], 320, axis=1)[:, :, None], 3, axis=2)
    out = degrade_webcam(
        image, rng=np.random.default_rng(0), noise_sigma=0.0, blur_sigma=0.0, jpeg_quality=None, row_shift_px=shift
    )
    # content moves down by `shift` rows: the phase of the wave lags by 2 pi shift / period
    inner = slice(24, 216)
    basis = np.exp(-2j * np.pi * rows[inner] / period)
    phase_in = np.angle((image[inner, 100, 0] * basis).sum())
    phase_out = np.angle((out[inner, 100, 0] * basis).sum())
    measured = -(phase_out - phase_in) * period / (2 * np.pi)
    assert abs(measured - shift) < 0.02, measured


# ------------------------------------------------------------------------------- contact shadows


@pytest.mark.parametrize("rho", [0.0, 8.0, 15.0, 30.0])
def test_contact_shadow_is_the_occluded_sky_fraction(rho):
    # Monte Carlo: cosine-weighted directions from a floor point, the fraction hitting the sphere
    sphere = Sphere(centre_cm=[rho, 0.0, 10.0], radius_cm=10.0)
    rng = np.random.default_rng(0)
    n = 400_000
    a, b = rng.random(n), rng.random(n)
    r, phi = np.sqrt(a), 2 * np.pi * b
    dirs = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - a)])
    hit = np.isfinite(sphere.intersect(np.array([0.0, 0.0, 1e-9]), dirs))
    strength = 0.8
    factor = float(contact_shadow(np.zeros((1, 3)), [sphere], strength=strength)[0])
    # the documented model: strength x fraction, less the 0.03 cut-off, rescaled
    expected = 1.0 - max(strength * hit.mean() - 0.03, 0.0) / 0.97
    assert abs(factor - expected) < 0.01, (factor, expected, hit.mean())


def test_fast_contact_shadows_match_ray_casting():
    left, _ = _rig(POSES[0])
    floor = Floor(seed=2, ribbon=Ribbon.from_spec(SCALE2, start_cm=85.0))
    balls = [
        Sphere(centre_cm=[-15.0, 100.0, 10.0], radius_cm=10.0),
        Sphere(centre_cm=[20.0, 170.0, 10.0], radius_cm=10.0),
    ]
    crop = left.crop(0, 60, left.width, 180)  # rows that hold the balls and their shadows
    slow = render(crop, [floor, *balls], supersample=2, contact_shadows=0.45).astype(float)
    fast = SceneRenderer(crop, [floor], supersample=2, contact_shadows=0.45).render(balls).astype(float)
    plain = SceneRenderer(crop, [floor], supersample=2).render(balls).astype(float)
    diff = np.abs(slow - fast).max(axis=2)
    assert np.percentile(diff, 99) <= 2 and np.median(diff) == 0
    darker = (plain - fast).max(axis=2)
    assert darker.max() > 20  # a visible shadow next to the balls ...
    u, v, _ = crop.project(np.array([[-15.0, 160.0, 0.0]]))  # ... and none 50 cm from both
    assert darker[int(v[0]) - 3 : int(v[0]) + 4, int(u[0]) - 3 : int(u[0]) + 4].max() <= 1
