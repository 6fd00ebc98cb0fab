"""Colour and obstacle detectors on rendered scenes (several rigs, ball positions, floors)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.detect import colour as detect
from service.detect.classes import DEFAULT_CLASSES, ORANGE_BALL, ColourClass
from service.sim import render
from service.sim.degrade import degrade_webcam
from service.sim.scene_renderer import SceneRenderer
from tests.support import daemon_scenes as scenes


@pytest.mark.parametrize("rig_index", range(len(scenes.RIGS)))
def test_single_balls_are_found_with_their_centre(rig_index):
    setup = scenes.rig(rig_index)
    rng = np.random.default_rng(10 + rig_index)
    centre_errors, found = [], 0
    positions = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=20)
    for centre in positions:
        left, _ = scenes.render_pair(setup, [centre], rng)
        dets = detect.detect_colour(left, [scenes.BALL_CLASS])
        u, v, _ = setup["left"].project(centre[None])
        near = [d for d in dets if math.hypot(d.u - u[0], d.v - v[0]) < 3.0]
        if near:
            found += 1
            d = near[0]
            centre_errors.append(math.hypot(d.u - u[0], d.v - v[0]))
            x0, y0, x1, y1 = d.bbox
            assert x0 <= d.u < x1 and y0 <= d.v < y1
            assert d.contact_v > d.v and 0.0 < d.score <= 1.0
        assert len(dets) <= 1, "one ball, no false positives on the floor"
    assert found == len(positions)
    # the circle centre is the sphere centre's image to a fraction of a pixel
    assert np.median(centre_errors) < 0.5 and max(centre_errors) < 1.5


def test_touching_balls_are_split():
    setup = scenes.rig(2)
    rng = np.random.default_rng(5)
    cam = setup["left"]
    near = np.array([0.0, 150.0, scenes.RADIUS_CM])
    # a farther ball straight behind, partly hidden by the near one
    far = np.array([12.0, 190.0, scenes.RADIUS_CM])
    left, _ = scenes.render_pair(setup, [near, far], rng)
    dets = detect.detect_colour(left, [scenes.BALL_CLASS])
    assert len(dets) == 2
    for centre in (near, far):
        u, v, _ = cam.project(centre[None])
        assert min(math.hypot(d.u - u[0], d.v - v[0]) for d in dets) < 1.5


def test_hue_range_wraps_around_red():
    cam, _ = render.stereo_rig(f_px=420, baseline_cm=10, camera_height_cm=50, pitch_deg=20)
    floor = render.Floor(style="carpet", seed=2)
    crimson = render.Sphere(np.array([-30.0, 150.0, 8.0]), 8.0, colour_bgr=(40.0, 30.0, 215.0))  # hue ≈ 178
    scarlet = render.Sphere(np.array([30.0, 150.0, 8.0]), 8.0, colour_bgr=(30.0, 40.0, 215.0))  # hue ≈ 2
    image = SceneRenderer(cam, [floor], supersample=2).render([crimson, scarlet])
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    centres = []
    for ball in (crimson, scarlet):
        u, v, _ = cam.project(ball.centre_cm[None])
        centres.append((u[0], v[0]))
    assert hsv[int(centres[0][1]), int(centres[0][0]), 0] >= 170 and hsv[int(centres[1][1]), int(centres[1][0]), 0] <= 5

    def found(klass):
        dets = detect.detect_colour(image, [klass], hsv=hsv)
        return sorted(i for i, (u, v) in enumerate(centres) if any(math.hypot(d.u - u, d.v - v) < 1.0 for d in dets))

    assert found(ColourClass("red", (((170, 120, 60), (8, 255, 255)),))) == [0, 1]  # low > high: wraps
    assert found(ColourClass("red", (((170, 120, 60), (179, 255, 255)),))) == [0]
    assert found(ColourClass("red", (((0, 120, 60), (8, 255, 255)),))) == [1]
    assert found(ORANGE_BALL) == []


def test_posts_report_their_foot():
    cam, _ = render.stereo_rig(f_px=420, baseline_cm=10, camera_height_cm=50, pitch_deg=20)
    floor = render.Floor(style="carpet", seed=2)
    # a yellow post: an upright board standing on the floor, 150 cm ahead
    post = render.TexturedPlane(
        centre_cm=[20.0, 150.0, 30.0],
        normal=[0.0, -1.0, 0.0],
        axis_u=[1.0, 0.0, 0.0],
        size_cm=(8.0, 60.0),
        colour_bgr=(30.0, 220.0, 230.0),
        contrast=0.05,
        seed=1,
    )
    image = render.render(cam, [floor, post], supersample=2)
    klass = ColourClass("post", (((22, 120, 80), (38, 255, 255)),), kind="post", min_area_px=30)
    dets = detect.detect_colour(image, [klass])
    assert len(dets) == 1
    u_foot, v_foot, _ = cam.project(np.array([[20.0, 150.0, 0.0]]))
    assert abs(dets[0].contact_v - v_foot[0]) < 1.5 and abs(dets[0].u - u_foot[0]) < 1.5


def test_empty_floors_give_no_balls():
    for style in ("carpet", "wood"):
        cam, _ = render.stereo_rig(f_px=420, baseline_cm=10, camera_height_cm=50, pitch_deg=20)
        image = SceneRenderer(cam, [render.Floor(style=style, seed=4)], supersample=2).render([])
        image = degrade_webcam(image, rng=np.random.default_rng(1))
        assert detect.detect_colour(image, DEFAULT_CLASSES) == []


def test_obstacles_are_regions_of_similar_close_disparity():
    disparity = np.full((60, 80), np.nan, np.float32)
    disparity[10:30, 10:25] = 20.0 + np.random.default_rng(0).normal(0, 0.2, (20, 15))  # near box
    disparity[35:55, 50:75] = 9.0  # farther box
    disparity[5, 70] = 40.0  # a stray match: too few points
    dets = detect.detect_obstacles(disparity, min_disparity=5.0, min_points=10)
    assert [d.label for d in dets] == ["obstacle", "obstacle"]
    assert dets[0].bbox == (10, 10, 25, 30) and dets[1].bbox == (50, 35, 75, 55)  # nearest first
    assert dets[0].contact_v == 29.0
    assert detect.detect_obstacles(disparity, min_disparity=15.0, min_points=10)[0].bbox == (10, 10, 25, 30)
    exclude = np.zeros(disparity.shape, bool)
    exclude[:32, :] = True
    assert len(detect.detect_obstacles(disparity, min_disparity=5.0, min_points=10, exclude=exclude)) == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(label="", hsv_ranges=(((0, 0, 0), (10, 255, 255)),)),
        dict(label="x", hsv_ranges=(((0, 0, 0), (190, 255, 255)),)),
        dict(label="x", hsv_ranges=(((0, 200, 0), (10, 100, 255)),)),
        dict(label="x", hsv_ranges=()),
        dict(label="x", hsv_ranges=(((0, 0, 0), (10, 255, 255)),), kind="cube"),
        dict(label="x", hsv_ranges=(((0, 0, 0), (10, 255, 255)),), min_area_px=0),
        dict(label="x", hsv_ranges=(((0, 0), (10, 255, 255)),)),
    ],
)
def test_bad_colour_classes_are_refused(kwargs):
    with pytest.raises(ValueError):
        ColourClass(**kwargs)


def test_bad_images_are_refused():
    with pytest.raises(ValueError, match="BGR"):
        detect.detect_colour(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        detect.detect_colour(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError):
        detect.detect_obstacles(np.zeros((10, 10), np.uint8), min_disparity=1.0)
