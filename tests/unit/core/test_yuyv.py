"""The YUYV camera format: `from_yuyv` is OpenCV's conversion and Y plane, bit for bit."""

from __future__ import annotations

import cv2
import numpy as np

from service.core.yuyv import from_yuyv, from_yuyv_joined, to_yuyv, warm_kernels, yuyv_planes


def test_every_y_u_v_converts_as_opencv_does():
    ys = np.arange(256, dtype=np.uint8)
    for u0 in range(0, 256, 32):  # 8 slices of 32 U × 256 V rows, each row every Y twice
        u, v = np.meshgrid(np.arange(u0, u0 + 32, dtype=np.uint8), np.arange(256, dtype=np.uint8), indexing="ij")
        raw = np.empty((32 * 256, 512, 2), np.uint8)
        raw[:, :, 0] = np.concatenate([ys, ys[::-1]])[None, :]  # each (Y, U, V) at both places of a pair
        raw[:, 0::2, 1] = u.reshape(-1, 1)
        raw[:, 1::2, 1] = v.reshape(-1, 1)
        got = from_yuyv(raw.tobytes(), 512, 32 * 256)
        assert got is not None
        assert np.array_equal(got[0], cv2.cvtColor(raw, cv2.COLOR_YUV2BGR_YUYV))
        assert np.array_equal(got[1], raw[:, :, 0])


def test_a_camera_frame_round_trips_as_opencv_does():
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (5, 5), 1.5)
    data = to_yuyv(image)
    planes = yuyv_planes(data, 320, 240)
    bgr, grey = from_yuyv(np.frombuffer(data, np.uint8), 320, 240)
    assert bgr.shape == (240, 320, 3) and grey.shape == (240, 320)
    assert bgr.flags.c_contiguous and grey.flags.c_contiguous and bgr.flags.writeable
    assert np.array_equal(bgr, cv2.cvtColor(planes, cv2.COLOR_YUV2BGR_YUYV))
    assert np.array_equal(grey, cv2.extractChannel(planes, 0))


def test_a_wrong_size_is_none():
    assert from_yuyv(b"\0" * 100, 320, 240) is None
    assert from_yuyv(b"\0" * (2 * 3 * 2), 3, 2) is None  # odd width: no whole pixel pairs


def test_a_joined_pair_is_each_view_converted_alone():
    rng = np.random.default_rng(4)
    left, right = (cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (5, 5), 1.5) for _ in "lr")
    data_l, data_r = to_yuyv(left), to_yuyv(right)
    (bgr_l, bgr_r), (grey_l, grey_r), (raw_l, raw_r) = from_yuyv_joined(data_l + data_r, 320, 240)
    for bgr, grey, raw, data in ((bgr_l, grey_l, raw_l, data_l), (bgr_r, grey_r, raw_r, data_r)):
        alone = from_yuyv(data, 320, 240)
        assert np.array_equal(bgr, alone[0]) and np.array_equal(grey, alone[1])
        assert np.array_equal(raw, yuyv_planes(data, 320, 240))
        assert bgr.flags.c_contiguous and grey.flags.c_contiguous and raw.shape == (240, 320, 2)
    assert from_yuyv_joined(data_l + data_r[:-2], 320, 240) is None


def test_after_warm_kernels_a_pixel_pair_of_either_buffer_kind_converts_as_opencv_does():
    warm_kernels()
    pixel_pair = np.array([100, 50, 200, 180], np.uint8)
    expected = cv2.cvtColor(pixel_pair.reshape(1, 2, 2), cv2.COLOR_YUV2BGR_YUYV)
    assert np.array_equal(from_yuyv(pixel_pair, 2, 1)[0], expected)
    assert np.array_equal(from_yuyv_joined(pixel_pair.tobytes() * 2, 2, 1)[0][1], expected)
