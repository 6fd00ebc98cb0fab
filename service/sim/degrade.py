"""Webcam degradation of clean renderings, and a second camera's exposure.

`degrade_webcam` turns a clean rendering into something that looks like a cheap USB webcam's
MJPEG frame (soft optics, sensor noise, JPEG blocks, a residual vertical misalignment);
`FastDegrader` and `StreamDegrader` do the same for frame streams (a precomputed noise bank;
re-encoding only the blocks that changed). `Exposure`, `random_exposure` and `apply_exposure`
model how a second camera sees the same light differently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.sim.render import _to_uint8

__all__ = [
    "Exposure",
    "random_exposure",
    "apply_exposure",
    "degrade_webcam",
    "FastDegrader",
    "StreamDegrader",
]


def _check_image(image, name: str = "image") -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)) or img.shape[0] < 2 or img.shape[1] < 2:
        raise ValueError(f"{name} must be HxW or HxWx3, got shape {img.shape}")
    return img


def _degrade_params(noise_sigma, blur_sigma, jpeg_quality, row_shift_px) -> None:
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"noise_sigma must be >= 0, got {noise_sigma!r}")
    if not (math.isfinite(blur_sigma) and blur_sigma >= 0):
        raise ValueError(f"blur_sigma must be >= 0, got {blur_sigma!r}")
    if jpeg_quality is not None and (int(jpeg_quality) != jpeg_quality or not 1 <= jpeg_quality <= 100):
        raise ValueError(f"jpeg_quality must be an integer in 1..100 or None, got {jpeg_quality!r}")
    if not math.isfinite(row_shift_px):
        raise ValueError(f"row_shift_px must be finite, got {row_shift_px!r}")


def _blur_shift(img: np.ndarray, blur_sigma: float, row_shift_px: float) -> np.ndarray:
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=blur_sigma, sigmaY=blur_sigma, borderType=cv2.BORDER_REFLECT)
    if row_shift_px != 0.0:
        warp = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(row_shift_px)]])
        # float32: OpenCV 5.1's uint8 warpAffine rounds a pure translation to whole pixels
        img = _to_uint8(
            cv2.warpAffine(
                img.astype(np.float32),
                warp,
                (img.shape[1], img.shape[0]),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
        )
    return img


def _jpeg(img: np.ndarray, jpeg_quality: int | None) -> np.ndarray:
    if jpeg_quality is None:
        return img
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise ValueError("JPEG encoding failed")
    flag = cv2.IMREAD_COLOR if img.ndim == 3 else cv2.IMREAD_GRAYSCALE
    return cv2.imdecode(buf, flag)


@dataclass(frozen=True)
class Exposure:
    """How a second camera sees the same light differently (applied to a view in [0, 255]).

    out = gain · white_balance[c] · vignette(r) · 255·(in/255)^gamma + offset, with
    vignette(r) = 1 - vignetting·r², r the distance from the image centre over the half-diagonal.
    ``white_balance``: per-channel gains (B, G, R); a grey view takes their mean.
    """

    gain: float = 1.0
    gamma: float = 1.0
    offset: float = 0.0  # grey levels
    vignetting: float = 0.0  # fall-off at the corners, fraction
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


def random_exposure(rng: np.random.Generator) -> Exposure:
    """A plausible second webcam's exposure, drawn from ``rng``.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the draw (seed it for a reproducible camera).

    Returns
    -------
    Exposure
        Gain 0.7–1.4, gamma 0.8–1.25 (log-uniform), offset ±20 grey levels, vignetting 0–0.35,
        white balance 0.85–1.15 per channel: how far two cheap webcams differ.
    """
    return Exposure(
        gain=float(rng.uniform(0.7, 1.4)),
        gamma=float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))),
        offset=float(rng.uniform(-20.0, 20.0)),
        vignetting=float(rng.uniform(0.0, 0.35)),
        white_balance=tuple(float(g) for g in rng.uniform(0.85, 1.15, 3)),
    )


def apply_exposure(image: np.ndarray, exposure: Exposure) -> np.ndarray:
    """``image`` as a camera with ``exposure`` sees it (the matcher's costs must withstand this).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8
        Grey or BGR view.
    exposure : Exposure
        Gain, gamma, offset, vignetting and white balance (see `Exposure`).

    Returns
    -------
    uint8 array of the input's shape.
    """
    img = _check_image(image)
    height, width = img.shape[:2]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - (width - 1) / 2.0) ** 2 + (yy - (height - 1) / 2.0) ** 2) / (
        ((width - 1) / 2.0) ** 2 + ((height - 1) / 2.0) ** 2
    )
    scale = exposure.gain * (1.0 - exposure.vignetting * r2)
    linear = 255.0 * np.power(img.astype(np.float32) / 255.0, exposure.gamma)
    if img.ndim == 3:
        out = linear * scale[:, :, None] * np.asarray(exposure.white_balance, np.float32)[None, None, :]
    else:
        out = linear * scale * float(np.mean(exposure.white_balance))
    return _to_uint8(out + exposure.offset)


def degrade_webcam(
    image,
    *,
    rng: np.random.Generator,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.7,
    jpeg_quality: int | None = 75,
    row_shift_px: float = 0.0,
) -> np.ndarray:
    """Make a clean rendering look like a cheap USB webcam's MJPEG frame.

    Applied in the order light meets them: Gaussian blur (soft optics), a sub-pixel vertical
    shift (residual rectification error), additive Gaussian sensor noise, JPEG compression.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8
        Clean image.
    rng : numpy.random.Generator
        Source of the sensor noise (pass a seeded generator for reproducible frames).
    noise_sigma : float
        Standard deviation of the sensor noise, grey levels (0-255 scale).
    blur_sigma : float
        Standard deviation of the optical blur, pixels (0: none).
    jpeg_quality : int or None
        JPEG quality 1-100 of the MJPEG stream; None: no compression.
    row_shift_px : float
        Content moves down by this many rows (bilinear; negative moves up), pixels.

    Returns
    -------
    uint8 array of the input's shape.
    """
    img = _check_image(image)
    _degrade_params(noise_sigma, blur_sigma, jpeg_quality, row_shift_px)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    out = _blur_shift(np.ascontiguousarray(img), blur_sigma, row_shift_px)
    if noise_sigma > 0:
        noisy = out.astype(np.float32) + rng.normal(0.0, noise_sigma, out.shape).astype(np.float32)
        out = _to_uint8(noisy)
    return _jpeg(out, jpeg_quality)


class FastDegrader:
    """`degrade_webcam` for a frame stream: the sensor noise comes from a precomputed bank.

    Parameters
    ----------
    shape : tuple
        Image shape (H, W, 3) or (H, W).
    seed : int
        Seed of the noise bank.
    noise_sigma, blur_sigma, jpeg_quality
        As in `degrade_webcam`.
    bank : int
        Number of noise images in the bank; a frame takes a random bank image at a random
        offset, so consecutive frames do not repeat a pattern.

    Notes
    -----
    Noise is rounded to integer grey levels (a real sensor's noise after its ADC); sigma is
    matched within a few percent for sigma >= 1.
    """

    def __init__(
        self,
        shape,
        *,
        seed: int = 0,
        noise_sigma: float = 2.0,
        blur_sigma: float = 0.7,
        jpeg_quality: int | None = 75,
        bank: int = 4,
    ):
        _degrade_params(noise_sigma, blur_sigma, jpeg_quality, 0.0)
        self.shape = tuple(int(s) for s in shape)
        self.noise_sigma = float(noise_sigma)
        self.blur_sigma = float(blur_sigma)
        self.jpeg_quality = jpeg_quality
        self._pad = 64  # row offsets only: a block of whole rows is contiguous (no copy)
        rng = np.random.default_rng([seed, 0xD3])
        big = (bank, self.shape[0] + self._pad) + self.shape[1:]
        noise = np.rint(rng.normal(0.0, self.noise_sigma, big)) if noise_sigma > 0 else np.zeros(big)
        noise = np.clip(noise, -127, 127)
        self._pos = np.maximum(noise, 0).astype(np.uint8)
        self._neg = np.maximum(-noise, 0).astype(np.uint8)

    def __call__(self, image: np.ndarray, rng: np.random.Generator, *, row_shift_px: float = 0.0) -> np.ndarray:
        """Degrade one frame; ``rng`` picks the noise (bank image, offset)."""
        img = _check_image(image)
        if img.shape != self.shape:
            raise ValueError(f"image shape {img.shape} does not match the degrader's {self.shape}")
        out = _blur_shift(img, self.blur_sigma, row_shift_px)
        if self.noise_sigma > 0:
            k = int(rng.integers(len(self._pos)))
            dy = int(rng.integers(self._pad))
            h = self.shape[0]
            out = cv2.add(out, self._pos[k, dy : dy + h])
            out = cv2.subtract(out, self._neg[k, dy : dy + h])
        return _jpeg(out, self.jpeg_quality)


class StreamDegrader:
    """`degrade_webcam` for a stream over a static background: only what changed is re-encoded.

    A frame of a fixed camera is the static background except in a few blocks (the moving balls
    and their shadows, `SceneRenderer.render_regions`). This degrader holds a bank
    of fully degraded backgrounds (sensor noise + JPEG, each its own noise draw); a frame takes
    one of them and, in the changed blocks of JPEG's 16×16 macroblock grid (they coincide with
    those of a whole-frame encoding; blocks are quantised independently), the freshly rendered
    pixels with fresh noise, JPEG-encoded and decoded as patches.

    Parameters
    ----------
    background : (H, W, 3) uint8
        The clean static image (blur already applied, as `SceneRenderer.background`).
    seed : int
        Seed of the noise bank and of the degraded backgrounds.
    noise_sigma : float
        Sensor noise, grey levels.
    jpeg_quality : int or None
        JPEG quality 1-100; None: no compression.
    bank : int
        Number of degraded backgrounds (and noise images).

    Notes
    -----
    Against `degrade_webcam` on every whole frame: identical inside the changed blocks up to
    JPEG's chroma upsampling at a patch's border; the background's noise repeats among ``bank``
    draws instead of being new every frame (left and right views take independent draws).
    """

    _BLOCK = 16  # JPEG macroblock with 4:2:0 chroma subsampling, px

    def __init__(
        self,
        background: np.ndarray,
        *,
        seed: int = 0,
        noise_sigma: float = 2.0,
        jpeg_quality: int | None = 75,
        bank: int = 4,
        noise: "FastDegrader | None" = None,
    ):
        img = _check_image(background)
        _degrade_params(noise_sigma, 0.0, jpeg_quality, 0.0)
        if int(bank) != bank or bank < 1:
            raise ValueError(f"bank must be a positive integer, got {bank!r}")
        if noise is None:
            noise = FastDegrader(
                img.shape, seed=seed, noise_sigma=noise_sigma, blur_sigma=0.0, jpeg_quality=None, bank=int(bank)
            )
        elif noise.shape != img.shape or noise.noise_sigma != noise_sigma:
            raise ValueError(
                f"noise bank is for {noise.shape} at sigma {noise.noise_sigma}, "
                f"the background is {img.shape} at sigma {noise_sigma}"
            )
        self.shape = img.shape
        self.background = img
        self.jpeg_quality = jpeg_quality
        self._noise = noise  # its noise images only (shared, e.g. by both views of a rig)
        rng = np.random.default_rng([seed, 0x5D])
        self._bank = np.stack(
            [_jpeg(self._noisy(img, rng, 0, 0, img.shape[1], img.shape[0]), jpeg_quality) for _ in range(int(bank))]
        )
        self._bank.setflags(write=False)

    def _noisy(
        self,
        img: np.ndarray,
        rng: np.random.Generator,
        u0: int,
        v0: int,
        u1: int,
        v1: int,
        pick: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """``img`` (the rectangle u0..u1 × v0..v1 of a frame) plus sensor noise from the bank."""
        noise = self._noise
        if noise.noise_sigma <= 0:
            return img
        k, dy = pick if pick is not None else (int(rng.integers(len(noise._pos))), int(rng.integers(noise._pad)))
        img = cv2.add(img, noise._pos[k, dy + v0 : dy + v1, u0:u1])
        return cv2.subtract(img, noise._neg[k, dy + v0 : dy + v1, u0:u1])

    def _blocks(self, changed: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Rectangles ``(u0, v0, u1, v1)`` (px, end exclusive) covering the changed macroblocks:
        one per band of consecutive block rows with changes, over the columns changed in it.
        Fewer, larger patches: a JPEG call costs as much as ~6 blocks, the Python around it more."""
        b = self._BLOCK
        h, w = self.shape[:2]
        rows, cols = -(-h // b), -(-w // b)
        mask = np.asarray(changed, bool)
        if mask.shape != (rows, cols):
            raise ValueError(f"changed must be the {rows}x{cols} block mask of a {w}x{h} image, got {mask.shape}")
        marked = np.zeros(rows + 2, np.int8)
        marked[1:-1] = mask.any(axis=1)
        edges = np.flatnonzero(np.diff(marked))
        rects = []
        for r0, r1 in zip(edges[::2].tolist(), edges[1::2].tolist()):
            used = np.flatnonzero(mask[r0:r1].any(axis=0))
            rects.append((int(used[0]) * b, r0 * b, min(w, (int(used[-1]) + 1) * b), min(h, r1 * b)))
        return rects

    def __call__(self, image: np.ndarray, changed: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Degrade ``image``, which differs from the background only in the 16×16 blocks marked in
        ``changed`` (bool, ceil(H/16) × ceil(W/16), `SceneRenderer.render_regions`); ``rng``
        picks the background draw and the blocks' noise."""
        img = _check_image(image)
        if img.shape != self.shape:
            raise ValueError(f"image shape {img.shape} does not match the degrader's {self.shape}")
        out = self._bank[int(rng.integers(len(self._bank)))].copy()
        pick = (int(rng.integers(len(self._noise._pos))), int(rng.integers(self._noise._pad)))  # one draw per frame
        for u0, v0, u1, v1 in self._blocks(changed):
            patch = self._noisy(np.ascontiguousarray(img[v0:v1, u0:u1]), rng, u0, v0, u1, v1, pick)
            out[v0:v1, u0:u1] = _jpeg(patch, self.jpeg_quality)
        return out
