"""The rendered boards of `bench.bench_depth`: rigs, random board cases inside the field both
cameras see, and their rendering under webcam conditions (see that module's docstring).

A case is a textured fronto-parallel board (40–70 cm wide, random 1/f texture, 0.15–0.5 cm texels)
at a known depth in front of a textured wall; `render_case` ray-casts both views
(`service.sim.render`), degrades them like an MJPEG webcam and returns the ROI inside the board.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from service.core.geometry import PinholeCamera
from service.fusion.depth import search_range_px
from service.sim import render as rd
from service.sim.degrade import Exposure, apply_exposure, degrade_webcam
from service.sim.textures import procedural_texture


@dataclass(frozen=True)
class Rig:
    """A rectified stereo rig: focal length (px), baseline (cm), image size (px)."""

    focal_px: float = 586.491
    baseline_cm: float = 16.0
    width: int = 320
    height: int = 240

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def disparity_px(self, distance_cm: float) -> float:
        return self.focal_px * self.baseline_cm / distance_cm


PAPER_RIG = Rig()  # the CBMA paper's webcams: the old table
ISSUE9_RIG = Rig(focal_px=293.0)  # issue 9's target rig
RIGS = {"paper": PAPER_RIG, "issue9": ISSUE9_RIG}

F_PX = PAPER_RIG.focal_px
BASELINE_CM = PAPER_RIG.baseline_cm
WIDTH, HEIGHT = PAPER_RIG.width, PAPER_RIG.height
CX, CY = PAPER_RIG.cx, PAPER_RIG.cy
WINDOW = 13
MARGIN_PX = WINDOW // 2 + 2  # keep the ROI this far inside the common field
ROI_HALF_PX = 20
DISTANCES_CM = (30, 34, 40, 50, 60, 80, 100, 125, 150, 200, 250, 300, 350, 400)
# --min-range: the issue's 30-400 cm and boards nearer than a 0.3 m range (f = 293 px: 157 px is
# the largest disparity a 159-px search measures, 29.9 cm)
BELOW_RANGE_CM = (20, 25, 28)
RANGE_DISTANCES_CM = (30, 35, 40, 50, 60, 80, 100, 125, 150, 200, 250, 300, 350, 400)
BANDS_CM = ((30, 60), (60, 150), (150, 400.5))  # [lo, hi) per distance band of the summary
STRIP_ROWS = 80  # --strip / the test: render only rows around the ROI (the matchers are local)


def max_disparity_for(
    distance_cm: float, *, fixed_bands: bool = False, rig: Rig = PAPER_RIG, min_range_cm: float | None = None
) -> int:
    """Search range for a target at ``distance_cm`` (see the module docstring).

    ``min_range_cm``: the daemon's one range for every distance (`search_range_px`).
    """
    if min_range_cm is not None:
        return search_range_px(
            focal_px=rig.focal_px, baseline_cm=rig.baseline_cm, min_range_cm=min_range_cm, width=rig.width
        )
    if fixed_bands:
        if distance_cm >= 160:
            return 64
        if distance_cm >= 80:
            return 128
        if distance_cm >= 40:
            return 256
        return rig.width - 1
    d_near = rig.disparity_px(0.8 * distance_cm)
    return int(min(rig.width - 1, 16 * math.ceil(d_near / 16)))


@dataclass(frozen=True)
class BoardCase:
    """One rendered board: true depth, where it is in the left image, what it looks like."""

    distance_cm: float
    seed: int
    u_c: float  # ROI centre, left image, px
    v_c: float
    roi_half_px: int  # ROI half-width (half-height is roi_half_v_px)
    board_cm: tuple[float, float]
    texel_cm: float
    row_shift_px: float  # residual row error of the right view
    measurable: bool  # a common field wide enough for a window and a ROI
    loose: float = 0.0  # > 0: the ROI is the board's image box grown by this factor (a loose
    #                     detector box: the wall behind bleeds into it) instead of a box inside
    rig: Rig = field(default=PAPER_RIG)
    roi_half_v_px: int = ROI_HALF_PX

    @property
    def disparity_px(self) -> float:
        return self.rig.disparity_px(self.distance_cm)


def board_cases(
    distances=DISTANCES_CM,
    *,
    poses: int = 3,
    seed: int = 0,
    loose: float = 0.0,
    rig: Rig = PAPER_RIG,
    roi_inside: bool = False,
) -> list[BoardCase]:
    """``poses`` random boards per distance, each inside the field both cameras see.

    With ``loose`` > 0 the whole board is in that field and the ROI is its image box grown by
    ``loose`` (e.g. 1.3: about 40 % of the ROI shows the wall behind); boards must then be
    smaller than the image (distances ≳ 200 cm). ``roi_inside``: the ROI's rows also stay
    ``MARGIN_PX`` inside the board (the old mode keeps 41 rows, the paper rig's boards are that
    tall); the random draws are the same either way.
    """
    f, width, height = rig.focal_px, rig.width, rig.height
    rng = np.random.default_rng(seed)
    cases = []
    for distance in distances:
        d = rig.disparity_px(distance)
        lo, hi = d + MARGIN_PX, width - 1 - MARGIN_PX  # usable columns of the left view
        for k in range(poses):
            board = (float(rng.uniform(40, 70)), float(rng.uniform(30, 50)))
            if loose:
                hw, hh = 0.5 * f * board[0] / distance, 0.5 * f * board[1] / distance
                if hi - lo < 2 * hw or height < 2 * hh * loose + 2 * MARGIN_PX:
                    raise ValueError(f"a {board[0]:.0f} cm board at {distance} cm does not fit a loose ROI")
                cases.append(
                    BoardCase(
                        distance_cm=float(distance),
                        seed=int(rng.integers(1 << 30)),
                        u_c=float(rng.uniform(lo + hw, hi - hw)),
                        v_c=float(rng.uniform(hh * loose + MARGIN_PX, height - 1 - hh * loose - MARGIN_PX)),
                        roi_half_px=int(hw * loose),
                        board_cm=board,
                        texel_cm=float(rng.uniform(0.15, 0.5)),
                        row_shift_px=0.3 if k % 2 == 0 else -0.3,
                        measurable=True,
                        loose=float(loose),
                        rig=rig,
                    )
                )
                continue
            board_half_px = 0.5 * f * board[0] / distance
            half = int(min(ROI_HALF_PX, (hi - lo) / 2, board_half_px - MARGIN_PX))
            half_v = ROI_HALF_PX
            measurable = half >= 4
            if roi_inside:  # rows inside the board too: MARGIN_PX, or a 9-row ROI a half window inside
                board_half_v = 0.5 * f * board[1] / distance
                half_v = int(min(ROI_HALF_PX, max(4.0, board_half_v - MARGIN_PX)))
                measurable = measurable and board_half_v - half_v >= WINDOW // 2
            if measurable:
                u_c = float(rng.uniform(lo + half, hi - half))
            else:  # everything both views see: a strip narrower than one window
                half = max(1, int((width - d) / 2))
                u_c = width - 1 - (width - d) / 2
            v_c = float(rng.uniform(ROI_HALF_PX + STRIP_ROWS // 2 - 8, height - ROI_HALF_PX - STRIP_ROWS // 2 + 8))
            v_c = float(np.clip(v_c, ROI_HALF_PX + MARGIN_PX, height - 1 - ROI_HALF_PX - MARGIN_PX))
            cases.append(
                BoardCase(
                    distance_cm=float(distance),
                    seed=int(rng.integers(1 << 30)),
                    u_c=u_c,
                    v_c=v_c,
                    roi_half_px=half,
                    board_cm=board,
                    texel_cm=float(rng.uniform(0.15, 0.5)),
                    row_shift_px=0.3 if k % 2 == 0 else -0.3,
                    measurable=measurable,
                    rig=rig,
                    roi_half_v_px=half_v,
                )
            )
    return cases


@functools.lru_cache(maxsize=8)
def _wall_texture(variant: int) -> np.ndarray:
    """A tiled background texture (built once per variant: the FFT is the slow part)."""
    return procedural_texture((512, 512), seed=101 + variant, colour_bgr=(110, 120, 135), contrast=0.3)


def _strip_camera(camera: PinholeCamera, top: int, rows: int) -> PinholeCamera:
    """The same camera cropped to image rows top .. top + rows - 1 (same pixels, fewer rays)."""
    return PinholeCamera(
        camera.f_px, camera.cx, camera.cy - top, camera.width, rows, camera.position_cm, camera.world_to_camera
    )


WEBCAM = {"noise_sigma": 2.0, "blur_sigma": 0.7, "jpeg_quality": 75}  # degrade_webcam's defaults


def render_case(
    case: BoardCase,
    *,
    strip: bool = False,
    contrast: float = 0.45,
    webcam: dict | None = None,
    right_exposure: Exposure | None = None,
):
    """Render and degrade one case; returns (left, right, roi, row_offset). Each case is rendered
    once and kept between runs (tests/support/scene_cache.py; the same bytes as `_render_case`).
    """
    from tests.support import scene_cache

    options = dict(strip=strip, contrast=contrast, webcam=webcam, right_exposure=right_exposure)
    code = ("bench.depth_boards",)
    return scene_cache.cached("board case", (case, options), lambda: _render_case(case, **options), code=code)


def _render_case(
    case: BoardCase,
    *,
    strip: bool = False,
    contrast: float = 0.45,
    webcam: dict | None = None,
    right_exposure: Exposure | None = None,
):
    """Render and degrade one case (`render_case`).

    With ``strip`` only ``STRIP_ROWS`` rows around the ROI are rendered (top on a JPEG block
    boundary); ``roi`` is in the rendered image's coordinates and ``row_offset`` is the first
    rendered row of the full image (add it to ``cy`` handling: cy_strip = CY - offset).
    ``right_exposure``: the right camera's exposure (`service.sim.degrade.apply_exposure`), applied
    after blur, row error and noise and before JPEG (where a webcam's ISP sits). The full
    frame's geometry is kept for the vignetting in strip mode (the strip's rows of it).
    """
    rig = case.rig
    left_cam, right_cam = rd.stereo_rig(
        f_px=rig.focal_px,
        baseline_cm=rig.baseline_cm,
        width=rig.width,
        height=rig.height,
        camera_height_cm=50.0,
        pitch_deg=0.0,
    )
    z = case.distance_cm
    offset = ((case.u_c - rig.cx) * z / rig.focal_px, (case.v_c - rig.cy) * z / rig.focal_px)
    shape = (max(4, math.ceil(case.board_cm[1] / case.texel_cm)), max(4, math.ceil(case.board_cm[0] / case.texel_cm)))
    texture = procedural_texture(shape, seed=case.seed, colour_bgr=(128, 128, 128), contrast=contrast)
    board = rd.board_facing(left_cam, z, case.board_cm, offset_cm=offset, texture=texture)
    c2w = left_cam.camera_to_world
    wall_depth = z + max(60.0, 0.5 * z)
    wall = rd.TexturedPlane(
        centre_cm=left_cam.position_cm + wall_depth * c2w[:, 2],
        normal=-c2w[:, 2],
        axis_u=c2w[:, 0],
        size_cm=None,
        texture=_wall_texture(case.seed % 4),
        texel_cm=0.8,
    )
    top = 0
    rows = rig.height
    if strip and not case.loose:
        rows = STRIP_ROWS
        top = int(np.clip(8 * round((case.v_c - STRIP_ROWS / 2) / 8), 0, rig.height - STRIP_ROWS))
        left_cam, right_cam = _strip_camera(left_cam, top, STRIP_ROWS), _strip_camera(right_cam, top, STRIP_ROWS)
    rng = np.random.default_rng(case.seed)
    webcam = {**WEBCAM, **(webcam or {})}
    left = degrade_webcam(rd.render(left_cam, [board, wall], supersample=2), rng=rng, **webcam)
    right_clean = rd.render(right_cam, [board, wall], supersample=2)
    if right_exposure is None:
        right = degrade_webcam(right_clean, rng=rng, row_shift_px=case.row_shift_px, **webcam)
    else:
        sensor = degrade_webcam(
            right_clean, rng=rng, row_shift_px=case.row_shift_px, **{**webcam, "jpeg_quality": None}
        )
        if rows != rig.height:  # expose the full frame (vignetting is centred on it), keep the strip
            frame = np.zeros((rig.height,) + sensor.shape[1:], np.uint8)
            frame[top : top + rows] = sensor
            exposed = apply_exposure(frame, right_exposure)[top : top + rows]
        else:
            exposed = apply_exposure(sensor, right_exposure)
        right = degrade_webcam(
            np.ascontiguousarray(exposed), rng=rng, noise_sigma=0.0, blur_sigma=0.0, jpeg_quality=webcam["jpeg_quality"]
        )
    half_v = 0.5 * rig.focal_px * case.board_cm[1] / z * case.loose if case.loose else case.roi_half_v_px
    u0 = int(round(case.u_c - case.roi_half_px))
    u1 = int(round(case.u_c + case.roi_half_px)) + 1
    v0 = int(round(case.v_c - half_v)) - top
    v1 = int(round(case.v_c + half_v)) + 1 - top
    roi = (max(0, u0), max(0, v0), min(rig.width, u1), min(left.shape[0], v1))
    return left, right, roi, top
