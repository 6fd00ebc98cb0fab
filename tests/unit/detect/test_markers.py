"""Fiducial markers on rendered pairs (service/sim/markers.py): id, range by stereo and by size,
their agreement, the facing; the published object; the processor's stage on and off."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.calib.calibration import ideal_calibration
from service.core.geometry import RigGeometry
from service.daemon.processor import FrameProcessor
from service.detect import markers as mk
from service.sim.degrade import degrade_webcam
from service.sim.markers import marker_plane, yaw_of_normal
from service.sim.render import TexturedPlane, render, stereo_rig
from tests.support import scene_cache

F, B, W, H = 420.0, 8.0, 320, 240


def _pair(**scene):
    """`_render_pair`'s views, truth and left camera, kept between runs (tests/support/scene_cache.py)."""
    code = ("service.sim.markers", "service.sim.degrade", "service.sim.render")
    return scene_cache.cached("markers pair", scene, lambda: _render_pair(**scene), code=code)


def _render_pair(*, range_cm, yaw_deg=0.0, bearing_deg=0.0, marker_id=7, seed=0, f=F, b=B, pitch_deg=0.0):
    left, right = stereo_rig(f_px=f, baseline_cm=b, width=W, height=H, camera_height_cm=60.0, pitch_deg=pitch_deg)
    plane, truth = marker_plane(left, range_cm=range_cm, yaw_deg=yaw_deg, bearing_deg=bearing_deg, marker_id=marker_id)
    c2w = left.camera_to_world
    wall = TexturedPlane(
        centre_cm=left.position_cm + 500.0 * c2w[:, 2], normal=-c2w[:, 2], axis_u=c2w[:, 0], size_cm=None, seed=seed
    )
    rng = np.random.default_rng(seed)
    views = [degrade_webcam(render(cam, [plane, wall]), rng=rng) for cam in (left, right)]
    return views, truth, left


def _grey(views):
    return [cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for v in views]


def _detector(size_cm=20.0, **kw):
    return mk.MarkerDetector(
        focal_px=F, cx=(W - 1) / 2, cy=(H - 1) / 2, baseline_cm=B, max_disparity=160, size_cm=size_cm, **kw
    )


@pytest.mark.parametrize(
    "range_cm, yaw_deg, bearing_deg", [(60.0, 0.0, 0.0), (150.0, 35.0, -10.0), (250.0, -45.0, 8.0)]
)
def test_a_marker_is_found_and_ranged_both_ways(range_cm, yaw_deg, bearing_deg):
    views, truth, _ = _pair(range_cm=range_cm, yaw_deg=yaw_deg, bearing_deg=bearing_deg, marker_id=123)
    (m,) = _detector().detect(*_grey(views))
    assert m.marker_id == 123
    assert m.source == "both" and m.agree is True
    assert abs(m.range_cm / range_cm - 1) <= 0.02, (m.range_cm, m.stereo_cm, m.size_cm_range)
    assert abs(m.stereo_cm / range_cm - 1) <= 0.03 and abs(m.size_cm_range / range_cm - 1) <= 0.03
    assert abs(math.degrees(yaw_of_normal(m.normal) - truth.yaw_rad)) <= 5.0
    # the centre pixel is the projection of the truth's centre
    x, y, z = truth.centre_cam_cm
    assert abs(m.u - (F * x / z + (W - 1) / 2)) < 1.0 and abs(m.v - (F * y / z + (H - 1) / 2)) < 1.0


def test_a_misprinted_size_is_flagged_and_stereo_kept():
    views, _, _ = _pair(range_cm=120.0, yaw_deg=10.0)
    (m,) = _detector(size_cm=26.0).detect(*_grey(views))  # printed 20 cm, configured 26
    assert m.agree is False and m.source == "stereo"
    assert abs(m.range_cm / 120.0 - 1) <= 0.02 and m.size_cm_range > 1.2 * 120.0


def test_per_id_sizes_and_no_size_give_their_sources():
    views, _, _ = _pair(range_cm=100.0, marker_id=3)
    (m,) = _detector(size_cm=0.0).detect(*_grey(views))
    assert m.source == "stereo" and m.size_cm_range is None and m.agree is None
    assert abs(m.range_cm / 100.0 - 1) <= 0.02
    (m,) = _detector(size_cm=0.0, sizes_cm={3: 20.0}).detect(*_grey(views))
    assert m.source == "both" and m.size_cm == 20.0


def test_without_the_right_view_the_size_alone_ranges():
    (left, _), _, _ = _pair(range_cm=140.0)
    grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    (m,) = _detector().detect(grey, np.full_like(grey, 128))  # nothing to match in the right view
    assert m.source == "size" and m.stereo_cm is None and abs(m.range_cm / 140.0 - 1) <= 0.02


def test_no_marker_no_objects_and_bad_input_raises():
    views, _, _ = _pair(range_cm=150.0)
    left, right = _grey(views)
    assert _detector().detect(np.full_like(left, 200), np.full_like(right, 200)) == []
    with pytest.raises(ValueError, match="two H×W uint8"):
        _detector().detect(left, right[:, :-1])
    with pytest.raises(ValueError, match="unknown marker dictionary"):
        mk.MarkerDetector(dictionary="qr", focal_px=F, cx=0, cy=0, baseline_cm=B, max_disparity=10)


def test_between_whole_scans_only_the_seen_markers_neighbourhood_is_searched():
    views, _, _ = _pair(range_cm=150.0)
    left, right = _grey(views)
    det = _detector(scan_every=3)
    assert len(det.detect(left, right)) == 1  # a whole scan
    assert len(det.detect(left, right)) == 1  # around the marker seen
    blank_l, blank_r = np.full_like(left, 128), np.full_like(right, 128)
    assert det.detect(blank_l, blank_r) == []
    assert det.detect(left, right) != []  # whole again (the third pair after the first)


class _CountingDetector(mk.MarkerDetector):
    """Counts its cv2.aruco scans (whole view or window)."""

    scans = 0

    def _find(self, *args, **kw):
        self.scans += 1
        return super()._find(*args, **kw)


def test_a_tracked_marker_is_followed_without_a_scan_and_never_as_another_id():
    views, truth, _ = _pair(range_cm=150.0, yaw_deg=25.0, marker_id=7)
    left, right = _grey(views)
    det = _CountingDetector(
        focal_px=F, cx=(W - 1) / 2, cy=(H - 1) / 2, baseline_cm=B, max_disparity=160, size_cm=20.0, scan_every=4
    )
    (whole,) = det.detect(left, right)
    assert det.scans == 1
    # the next pair (new sensor noise, same scene): re-fitted at its corners, no scan
    views2, _, _ = _pair(range_cm=150.0, yaw_deg=25.0, marker_id=7, seed=1)
    (followed,) = det.detect(*_grey(views2))
    assert det.scans == 1
    assert followed.marker_id == 7 and followed.source == whole.source
    assert abs(followed.range_cm - truth.range_cm) / truth.range_cm < 0.01
    assert abs(followed.range_cm - whole.range_cm) / whole.range_cm < 0.005
    # another marker printed at the same place: its cells do not check, its window is scanned
    other, _, _ = _pair(range_cm=150.0, yaw_deg=25.0, marker_id=8, seed=2)
    got = det.detect(*_grey(other))
    assert det.scans == 2
    assert [m.marker_id for m in got] == [8]


def test_dictionaries_and_marker_images():
    assert mk.dictionary_size("apriltag_36h11") == 587 and mk.dictionary_size("4x4_50") == 50
    img = mk.marker_image("apriltag_36h11", 5, pixels_per_bit=4, border_bits=1)
    assert img.shape == (40, 40) and img[0, 0] == 255 and img[4, 4] == 0  # 8 cells of 4 px and a 4 px margin


def test_the_published_object_on_a_known_floor():
    views, truth, cam = _pair(range_cm=180.0, yaw_deg=20.0, pitch_deg=10.0)
    (m,) = _detector().detect(*_grey(views))
    geometry = RigGeometry(F, (W - 1) / 2, (H - 1) / 2, B, 60.0, 10.0)
    est = mk.marker_estimate(m, geometry, object_id=9)
    centre = cam.position_cm + cam.camera_to_world @ np.array(truth.centre_cam_cm)
    assert est.label == "marker" and est.marker_id == 7 and est.id == 9
    assert abs(est.forward_m - centre[1] / 100) < 0.03 and abs(est.lateral_m - centre[0] / 100) < 0.03
    assert abs(est.height_m - centre[2] / 100) < 0.03
    assert abs(est.distance_m - math.hypot(centre[0], centre[1]) / 100) < 0.03
    # the marker turned 20° about the camera's own (pitched) vertical: about the floor's nearly so
    assert abs(math.degrees(est.yaw_rad) - 20.0) < 5.0
    assert est.side_m == 0.2 and 0 < est.confidence <= 1


def test_the_processor_publishes_markers_only_when_on():
    views, _, _ = _pair(range_cm=130.0, marker_id=42)
    cal = ideal_calibration(f_px=F, baseline_cm=B, width=W, height=H)
    from service.core.model import StereoPair

    pair = StereoPair(views[0], views[1], 1, 1, 0)
    off = FrameProcessor(cal, max_disparity=48)
    assert off.markers.detector is None and "marker" not in off.class_ids
    assert not [e for e in off.process(pair).estimates if e.label == "marker"]
    on = FrameProcessor(cal, max_disparity=48, markers={"size_cm": 20.0, "scan_every": 2})
    (est,) = [e for e in on.process(pair).estimates if e.label == "marker"]
    assert est.marker_id == 42 and abs(est.range_m / 1.30 - 1) <= 0.02 and on.class_ids["marker"] == 254
