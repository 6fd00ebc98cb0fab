"""Procedural textures for the renderer and their sampling.

`procedural_texture` makes seeded, periodic random textures shaped by their spectrum (1/f noise
for boards, carpet pile, wood planks); `_bilinear` samples a texture at fractional texel
coordinates (OpenCV's remap), tiled or clamped at the border.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

__all__ = ["procedural_texture"]


@functools.lru_cache(maxsize=32)
def _noise_field(shape: tuple[int, int], seed: int, kind: str) -> np.ndarray:
    """Zero-mean, unit-std periodic noise (float32) shaped by its spectrum (FFT filtering)."""
    rows, cols = shape
    rng = np.random.default_rng([seed, 0x7E47])
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(rows)[:, None]
    fx = np.fft.rfftfreq(cols)[None, :]
    if kind == "pink":  # 1/f amplitude between wavelengths 2 and 80 texels: texture at all scales
        f = np.hypot(fx, fy)
        amp = np.where((f > 1 / 80) & (f < 0.5), 1.0 / np.maximum(f, 1e-6) ** 0.8, 0.0)
    elif kind == "carpet":  # fine pile (2-6 texels) plus a faint mottling (~60 texels)
        f = np.hypot(fx, fy)
        amp = np.exp(-(((f - 0.22) / 0.12) ** 2)) + 1.2 * np.exp(-((f / 0.02) ** 2)) * (f > 0)
    elif kind == "wood":  # grain along the rows: slow along y (rows), fast across (columns)
        f = np.hypot(fx, fy * 12.0)
        amp = np.where(f > 0, 1.0 / np.maximum(f, 1e-3) ** 0.9, 0.0) * (np.abs(fx) < 0.25)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    field_ = np.fft.irfft2(np.fft.rfft2(white) * amp, s=shape)
    field_ -= field_.mean()
    field_ /= field_.std() + 1e-12
    return field_.astype(np.float32)


def procedural_texture(
    shape: tuple[int, int], *, seed: int, kind: str = "pink", colour_bgr=(128, 128, 128), contrast: float = 0.35
) -> np.ndarray:
    """A random periodic texture, ready to tile.

    Parameters
    ----------
    shape : (rows, cols)
        Texture size, texels.
    seed : int
        Random seed (the same seed gives the same texture).
    kind : {"pink", "carpet", "wood"}
        ``pink``: 1/f noise with detail from 2 to 80 texels (boards); ``carpet``: fine pile with
        faint mottling; ``wood``: planks 24 texels wide whose length runs down the texture's
        rows (on the `Floor`: along world Y, away from the camera), grain along them.
    colour_bgr : 3 numbers
        Mean colour, BGR 0-255.
    contrast : float
        Relative standard deviation of the brightness modulation.

    Returns
    -------
    (rows, cols, 3) uint8 BGR texture, read-only (cached and shared: copy it to edit it).
    """
    rows, cols = (int(shape[0]), int(shape[1]))
    if rows < 4 or cols < 4:
        raise ValueError(f"texture shape must be at least 4x4, got {shape!r}")
    return _procedural_texture((rows, cols), int(seed), kind, tuple(float(c) for c in colour_bgr), float(contrast))


@functools.lru_cache(maxsize=16)
def _procedural_texture(shape, seed, kind, colour_bgr, contrast) -> np.ndarray:
    """Cached body of `procedural_texture` (read-only result: textures are shared)."""
    rows, cols = shape
    g = _noise_field((rows, cols), int(seed), kind).astype(np.float64)
    if kind == "wood":  # planks 24 columns wide, each a brightness offset, dark joints between
        plank = np.arange(cols) // 24
        offsets = np.random.default_rng([seed, 1]).normal(0.0, 0.6, plank.max() + 1)
        g = 0.7 * g + offsets[plank][None, :]
        g[:, (np.arange(cols) % 24) == 0] -= 2.5
    mod = 1.0 + contrast * np.clip(g, -2.8, 2.8)
    tex = np.asarray(colour_bgr, dtype=np.float64)[None, None, :] * mod[:, :, None]
    tex = np.clip(np.rint(tex), 0, 255).astype(np.uint8)
    tex.setflags(write=False)
    return tex


def _bilinear(texture: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, wrap: bool) -> np.ndarray:
    """Sample ``texture`` (R×C×3) at fractional texel coordinates (texel centres at integers).

    Bilinear (OpenCV's remap, 1/32-texel weights); ``wrap`` tiles the texture, otherwise the
    border texels extend. Returns (N, 3) float32.
    """
    n = rows.size
    if n == 0:
        return np.zeros((0, texture.shape[2]), np.float32)
    tr, tc = texture.shape[:2]
    if wrap:  # reduce in float64 first so that float32 keeps 1e-4 texel precision
        rows = np.mod(rows, tr)
        cols = np.mod(cols, tc)
    chunk = 1024  # remap maps must stay below SHRT_MAX per side: lay the points out in rows
    pad = (-n) % chunk
    map_x = np.pad(cols.astype(np.float32), (0, pad)).reshape(-1, chunk)
    map_y = np.pad(rows.astype(np.float32), (0, pad)).reshape(-1, chunk)
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1, texture.shape[2])[:n].astype(np.float32)


def _as_bgr_texture(image) -> np.ndarray:
    tex = np.asarray(image)
    if tex.dtype != np.uint8:
        raise ValueError(f"texture image must be uint8, got {tex.dtype}")
    if tex.ndim == 2:
        tex = np.repeat(tex[:, :, None], 3, axis=2)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.shape[0] < 2 or tex.shape[1] < 2:
        raise ValueError(f"texture image must be HxW or HxWx3 (at least 2x2), got {tex.shape}")
    return tex
