"""`service.detect.chroma_kernels.yuyv_to_bgr_interpolated`: OpenCV's YUYV→BGR where the chroma
is flat, each pixel's chroma interpolated where it is not, and the same pixels in a rectangle as
over the whole view."""

from __future__ import annotations

import cv2
import numpy as np

from service.core.yuyv import to_yuyv, yuyv_planes
from service.detect.chroma_kernels import yuyv_to_bgr_interpolated
from tests.support import daemon_scenes as scenes


def _whole(yuyv: np.ndarray) -> np.ndarray:
    out = np.zeros((*yuyv.shape[:2], 3), np.uint8)
    yuyv_to_bgr_interpolated(yuyv, 0, 0, yuyv.shape[1], yuyv.shape[0], out)
    return out


def test_flat_chroma_gives_opencvs_conversion_bit_for_bit():
    rng = np.random.default_rng(1)
    yuyv = np.empty((240, 320, 2), np.uint8)
    yuyv[:, :, 0] = rng.integers(0, 256, (240, 320))  # any luma, the full byte range
    chroma = rng.integers(0, 256, (240, 2))  # one U and V per row
    yuyv[:, 0::2, 1], yuyv[:, 1::2, 1] = chroma[:, :1], chroma[:, 1:]
    np.testing.assert_array_equal(_whole(yuyv), cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV))


def test_each_pixels_chroma_is_interpolated_between_the_pairs():
    # a colour edge in the middle of a pixel pair: OpenCV gives both pixels the pair's mean colour
    image = np.zeros((4, 16, 3), np.uint8)
    image[:, :7] = (20, 105, 235)  # the demo's ball orange
    image[:, 7:] = (90, 90, 90)
    yuyv = yuyv_planes(to_yuyv(image), 16, 4)
    repeated = cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV).astype(int)
    interpolated = _whole(yuyv).astype(int)
    u, v = yuyv[0, 6, 1], yuyv[0, 7, 1]  # the pair (6, 7): one U, V, the mean of its two pixels'
    assert u != yuyv[0, 4, 1] and u != yuyv[0, 8, 1] and v != yuyv[0, 5, 1] and v != yuyv[0, 9, 1]
    assert (interpolated[:, 6, 2] > repeated[:, 6, 2]).all()  # pixel 6 nearer the orange (more red)
    assert (interpolated[:, 7, 2] < repeated[:, 7, 2]).all()  # pixel 7 nearer the grey
    # flat parts away from the edge are OpenCV's
    np.testing.assert_array_equal(interpolated[:, :4], repeated[:, :4])
    np.testing.assert_array_equal(interpolated[:, 10:], repeated[:, 10:])
    # closer to the rendered colours than the repeated chroma on a rendered demo-like view
    setup = scenes.rig(0)
    rng = np.random.default_rng(2)
    left, _ = scenes.render_pair(setup, scenes.ball_positions(setup["left"], rng, n=3, right=setup["right"]), rng)
    yuyv = yuyv_planes(to_yuyv(left), left.shape[1], left.shape[0])
    err_repeated = np.abs(cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV).astype(int) - left).mean()
    err_interpolated = np.abs(_whole(yuyv).astype(int) - left).mean()
    assert err_interpolated < err_repeated


def test_a_rectangle_gets_the_whole_views_pixels_and_nothing_else_changes():
    rng = np.random.default_rng(3)
    yuyv = rng.integers(0, 256, (60, 90, 2), dtype=np.uint8)
    whole = _whole(yuyv)
    for x0, y0, x1, y1 in ((0, 0, 90, 60), (13, 7, 51, 39), (1, 0, 2, 1), (88, 58, 90, 60), (0, 10, 1, 20)):
        out = np.full((60, 90, 3), 7, np.uint8)
        yuyv_to_bgr_interpolated(yuyv, x0, y0, x1, y1, out)
        np.testing.assert_array_equal(out[y0:y1, x0:x1], whole[y0:y1, x0:x1])
        out[y0:y1, x0:x1] = 7
        assert (out == 7).all()
