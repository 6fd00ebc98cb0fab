"""The simulated rig behind ``ranging serve --demo``: a stereo pair looking at a floor with the
adapted-scale ribbon and orange balls rolling around, with exact truth.

Pure: `SimRig.pair(index)` is a deterministic function of the frame index (the daemon's frame
source wraps it and stamps the time). World frame and units as in ARCHITECTURE.md (X right,
Y forward, Z up, cm; origin = the floor point below the left camera's centre).

Where balls go: each ball stays entirely inside both views (``ball_view="whole"``; or with
its centre and lower half in view, ``"lower-half"``) and within the requested ground distances,
in its own lane (`service.sim.lanes`: the region where that holds, in closed form from the pose,
cut into depth bands and lateral slots), wandering smoothly (sums of sines, seeded, under
~0.5 m/s), so balls never interpenetrate (a near ball may still hide part of a far one in the
image, as in real life). What the pose allows: at the default 50 cm / 20° down-tilt a whole ball
is seen from 0.86 m to 1.93 m (the top image row meets the floor at 3.4 m, but a farther ball's
top is cut off); with ``pitch_deg=15`` balls roam 1.0-3.8 m.

The ribbon is laid where the left view sees its near end (`SimRig` ``ribbon_start``), since
the table builder needs it: the 65 cm of the spec is below the default view's bottom row
(81 cm), so it goes to 85 cm there. Balls cast soft contact shadows.

The static scene is rendered once (and kept by the daemon, `background_store`); per frame only
the balls and their shadows are composited (`service.sim.scene_renderer.SceneRenderer`) and only
their 16×16 blocks get fresh noise and JPEG (`service.sim.degrade.StreamDegrader`).
"""

from __future__ import annotations

import json
import math

import numpy as np

from calibration_tables.ribbon import PACKAGE_DIR, load_ribbon
from service.core.geometry import PinholeCamera
from service.core.model import TruthObject
from service.sim.degrade import FastDegrader, StreamDegrader, _blur_shift
from service.sim.lanes import GAP_CM, BallRoom
from service.sim.render import Floor, Ribbon, Sphere, TexturedPlane, stereo_rig
from service.sim.scene_renderer import SceneRenderer
from service.sim.turning import TurnedViews, TurnSchedule, turned_truth

__all__ = ["SimRig", "SCALE2_RIBBON", "SIM_VERSION"]

# Bumped whenever the same parameters render different images (the sim's on-disk caches and the
# key of a stored loop, `SimRig.frames_key`, include it).
SIM_VERSION = 2

# Adapted scale 2.0 (Zuckerman & Kolberg 2017, section VIII: 5 / 10 / 20 cm stripes for the
# short / middle / long range), read from the shipped calibration_tables/scale2.toml (the ribbon
# users print).
SCALE2_RIBBON = load_ribbon(PACKAGE_DIR / "scale2.toml").to_dict()

BALL_RADIUS_CM = 10.0  # a size-5 football / RoboCup ball is ~11 cm; 10 cm keeps the numbers round
BALL_BGR = (20.0, 105.0, 235.0)  # orange (OpenCV hue ~13 of 180, saturation ~0.9)
WALL_Y_CM = 600.0  # a far wall, seen only when the rig looks up (pitch < ~17 deg at 50 cm)
_SPEED_CM_S = 25.0  # per-axis speed limit of the trajectories


class SimRig:
    """A simulated stereo rig with moving balls and exact truth.

    Parameters
    ----------
    f_px : float
        Focal length, pixels (default: the CBMA paper's 320×240 webcams).
    baseline_cm : float
        Stereo baseline, cm.
    width, height : int
        Image size, pixels.
    camera_height_cm, pitch_deg, yaw_deg, roll_deg : float
        Pose of the rig (see `service.sim.render.stereo_rig`).
    ribbon : dict or None
        Ribbon spec (``start_cm, width_cm, first, stripes_cm``, optional ``offset_cm``,
        ``yaw_deg``); default `SCALE2_RIBBON`. None: no ribbon.
    balls : int
        Number of balls (0 allowed); `ValueError` if they cannot all fit in the view.
    seed : int
        Seeds the floor texture, the trajectories and the sensor noise.
    degrade : bool
        Apply webcam degradation (blur, noise, JPEG).
    distance_range_m : (float, float)
        Ground distances the balls keep to, metres (further limited by what the cameras see).
    fps : float
        Frame rate the trajectories are timed with (``t = index / fps``).
    floor_style : {"carpet", "wood"}
        Floor texture.
    row_shift_px : float
        Residual vertical misalignment of the right image, pixels (0: perfectly rectified).
    noise_sigma, blur_sigma : float
        Webcam degradation (grey levels, pixels).
    jpeg_quality : int or None
        MJPEG quality (None: no compression; it is about half of a pair's cost).
    supersample : int
        Rays per pixel along each axis for the one-off static background (start-up time).
    ribbon_start : {"auto", "spec"}
        ``auto``: if the spec's near end would lie below the bottom of the left view, the ribbon
        is laid further out (near end on the next multiple of 5 cm that is at least 4 px inside
        the image), because the table builder must see the near end; `ribbon_spec` reports
        where it lies. ``spec``: lay it exactly at ``start_cm``.
    ball_view : {"whole", "lower-half"}
        ``whole``: every ball is wholly inside both images (at the default pose this confines
        balls to about 0.86-1.93 m, because the 20° down-tilt cuts the top of farther balls);
        ``lower-half``: the top of a far ball may be cut off by the image's top edge, but its
        centre and everything below stay in view (about 0.86-2.7 m at the default pose).
    contact_shadows : float
        Strength (0-1) of the soft shadow each ball casts on the floor around its foot (diffuse
        room light; `service.sim.render.contact_shadow`); 0: none (slightly cheaper).
    loop_s : float or None
        The motion repeats every ``loop_s`` seconds (rounded to whole frames, `loop_frames`):
        each sine's frequency is rounded down to a whole number of cycles per loop (at least
        one), so paths are smooth across the wrap and frame ``k`` equals frame ``k + loop_frames``
        (images, noise and truth), which lets a source render each loop frame once.
        None: aperiodic (the sines' free periods).
    background_store : optional
        Keeps the rendered static backgrounds between runs (start-up time): an object with
        ``load(key) -> [left, right] | None`` and ``save(key, [left, right])``, ``key`` a string
        naming every parameter the images depend on (the caller adds the renderer's code
        version); see `service.sim.cache.BackgroundCache`. None: render at every start.
        Kept as ``self.background_store``: `service.sim.source.SimSource` also keeps a periodic
        rig's rendered loop there (under `frames_key`) when the store has ``load_arrays`` and
        ``save_arrays``.
    """

    def __init__(
        self,
        *,
        f_px: float = 586.491,
        baseline_cm: float = 16.0,
        width: int = 320,
        height: int = 240,
        camera_height_cm: float = 50.0,
        pitch_deg: float = 20.0,
        yaw_deg: float = 0.0,
        roll_deg: float = 0.0,
        ribbon: dict | None = SCALE2_RIBBON,
        balls: int = 2,
        seed: int = 0,
        degrade: bool = True,
        distance_range_m: tuple[float, float] = (0.6, 4.0),
        fps: float = 30.0,
        floor_style: str = "carpet",
        row_shift_px: float = 0.0,
        noise_sigma: float = 2.0,
        blur_sigma: float = 0.7,
        jpeg_quality: int | None = 75,
        supersample: int = 3,
        ribbon_start: str = "auto",
        ball_view: str = "whole",
        contact_shadows: float = 0.4,
        background_store=None,
        loop_s: float | None = 20.0,
        turn_rate_rad_s: float = 0.0,
        skew_ms: float = 0.0,
    ):
        # every argument the frames depend on, first thing (the key of a stored loop, `frames_key`);
        # the robot's turning only when asked (the stores of a still rig keep their keys)
        self._params = {k: v for k, v in locals().items() if k not in ("self", "background_store")}
        if not turn_rate_rad_s and not skew_ms:
            del self._params["turn_rate_rad_s"], self._params["skew_ms"]
        d_lo, d_hi = _check_counts_and_range(balls, seed, fps, distance_range_m)
        self.version = SIM_VERSION
        self.background_store = background_store
        self.seed = int(seed)
        self.fps = float(fps)
        self.degrade = bool(degrade)
        self.row_shift_px = float(row_shift_px)
        self.radius_cm = BALL_RADIUS_CM
        self._place_cameras(f_px, baseline_cm, width, height, camera_height_cm, pitch_deg, yaw_deg, roll_deg)
        self._ribbon = self._lay_ribbon(ribbon, ribbon_start) if ribbon is not None else None
        if floor_style not in ("carpet", "wood"):
            raise ValueError(f"floor_style must be 'carpet' or 'wood', got {floor_style!r}")
        bake_blur = blur_sigma if degrade else 0.0
        self._renderers = self._scene_renderers(floor_style, supersample, bake_blur, contact_shadows)
        self._degraders(noise_sigma, jpeg_quality)
        if ball_view not in ("whole", "lower-half"):
            raise ValueError(f"ball_view must be 'whole' or 'lower-half', got {ball_view!r}")
        self.ball_view = ball_view
        self._room = BallRoom(
            self.cameras, radius_cm=self.radius_cm, ball_view=ball_view, d_lo_cm=100.0 * d_lo, d_hi_cm=100.0 * d_hi
        )
        self._lanes = self._room.make_lanes(int(balls))
        self._plan_paths(loop_s)
        # turning now and then (service.sim.turning), the right view skew_ms after the left
        self.schedule = TurnSchedule(float(turn_rate_rad_s)) if turn_rate_rad_s else None
        self.skew_ns = round(float(skew_ms) * 1e6)
        self._turn_args = dict(floor_style=floor_style, supersample=supersample, blur_sigma=bake_blur)
        self._turn_args["contact_shadows"] = contact_shadows
        self._turned: TurnedViews | None = None

    # ------------------------------------------------------------------ set-up steps

    def _place_cameras(self, f_px, baseline_cm, width, height, camera_height_cm, pitch_deg, yaw_deg, roll_deg) -> None:
        """The rectified pair (`service.sim.render.stereo_rig`) at the pose, kept in `pose`."""
        self.pose = dict(
            camera_height_cm=float(camera_height_cm),
            pitch_deg=float(pitch_deg),
            yaw_deg=float(yaw_deg),
            roll_deg=float(roll_deg),
        )
        self.left_camera, self.right_camera = stereo_rig(
            f_px=f_px, baseline_cm=baseline_cm, width=width, height=height, **self.pose
        )
        self.baseline_cm = float(baseline_cm)

    def _scene_renderers(
        self, floor_style: str, supersample: int, bake_blur: float, contact_shadows: float
    ) -> tuple[SceneRenderer, SceneRenderer]:
        """One `SceneRenderer` per view over the static scene's two images: from the store when it
        has them (a pure function of these parameters and the renderer's code), else rendered and
        offered to it."""
        store = self.background_store
        height, width = self.left_camera.height, self.left_camera.width
        key = self._background_key(floor_style=floor_style, supersample=supersample, blur_sigma=bake_blur)
        backgrounds = store.load(key) if store is not None else None
        if backgrounds is not None and (
            len(backgrounds) != 2
            or any(np.asarray(b).dtype != np.uint8 or np.asarray(b).shape != (height, width, 3) for b in backgrounds)
        ):
            backgrounds = None
        static = () if backgrounds is not None else self._static_scene(floor_style)
        renderers = tuple(
            SceneRenderer(
                cam,
                static,
                supersample=supersample,
                blur_sigma=bake_blur,
                contact_shadows=contact_shadows,
                background=bg,
            )
            for cam, bg in zip((self.left_camera, self.right_camera), backgrounds or (None, None))
        )
        if backgrounds is None and store is not None:
            store.save(key, [r.background for r in renderers])
        return renderers  # the static scene's textures go with `static`: only the backgrounds stay

    def _degraders(self, noise_sigma: float, jpeg_quality: int | None) -> None:
        """The webcam degradation: a noise bank (whole views) and, per view, a `StreamDegrader`
        that degrades afresh only the blocks the balls change (the static rest from a bank)."""
        height, width = self.left_camera.height, self.left_camera.width
        self._degrader = FastDegrader(
            (height, width, 3), seed=self.seed, noise_sigma=noise_sigma, blur_sigma=0.0, jpeg_quality=jpeg_quality
        )
        self._streams = (
            tuple(
                StreamDegrader(
                    r.background,
                    seed=2 * self.seed + view,
                    noise_sigma=noise_sigma,
                    jpeg_quality=jpeg_quality,
                    noise=self._degrader,
                )
                for view, r in enumerate(self._renderers)
            )
            if self.degrade
            else ()
        )

    def _plan_paths(self, loop_s: float | None) -> None:
        """Each ball's path: per axis two sines, periods 5-14 s, slowed down where the lane is wide so
        that each axis stays below `_SPEED_CM_S` (a slow roll); with ``loop_s``, whole cycles per
        loop so that the motion repeats every `loop_frames` frames."""
        rng = np.random.default_rng([self.seed, 0xBA11])
        self._freq = 2 * np.pi / rng.uniform(5.0, 14.0, size=(len(self._lanes), 2, 2))
        for k, lane in enumerate(self._lanes):
            spans = (self._room.lane_x_span(lane), lane.y_hi - lane.y_lo)
            for axis, span in enumerate(spans):
                # q in [0, 1] maps to `span` cm: |dx/dt| <= span / 2 * max(omega)
                limit = 2.0 * _SPEED_CM_S / max(span, 1e-6)
                self._freq[k, axis] = np.minimum(self._freq[k, axis], limit)
        self._phase = rng.uniform(0, 2 * np.pi, size=(len(self._lanes), 2, 2))
        self.loop_frames: int | None = None
        if loop_s is not None:
            if not (math.isfinite(loop_s) and loop_s > 0):
                raise ValueError(f"loop_s must be positive or None, got {loop_s!r}")
            self.loop_frames = max(1, round(loop_s * self.fps))
            loop_t = self.loop_frames / self.fps  # s
            # whole cycles per loop, rounded down (keeps the speed limit), at least one
            cycles = np.maximum(1.0, np.floor(self._freq * loop_t / (2 * np.pi)))
            self._freq = 2 * np.pi * cycles / loop_t
        self._weight = rng.uniform(0.3, 0.7, size=(len(self._lanes), 2, 1))

    def _static_scene(self, floor_style: str) -> tuple:
        floor = Floor(style=floor_style, seed=self.seed, ribbon=self._ribbon)
        wall = TexturedPlane(
            centre_cm=[0.0, WALL_Y_CM, 100.0],
            normal=[0.0, -1.0, 0.0],
            axis_u=[1.0, 0.0, 0.0],
            size_cm=None,
            seed=self.seed + 1,
            texel_cm=1.0,
            colour_bgr=(175.0, 185.0, 195.0),
            contrast=0.2,
        )
        return floor, wall

    def _background_key(self, *, floor_style: str, supersample: int, blur_sigma: float) -> str:
        """Every parameter the static backgrounds depend on, as canonical JSON."""
        cams = [
            dict(
                f_px=c.f_px,
                cx=c.cx,
                cy=c.cy,
                width=c.width,
                height=c.height,
                position_cm=[float(x) for x in c.position_cm],
                world_to_camera=[float(x) for x in np.asarray(c.world_to_camera).ravel()],
            )
            for c in (self.left_camera, self.right_camera)
        ]
        ribbon = self._ribbon.spec() if self._ribbon is not None else None
        return json.dumps(
            dict(
                version=SIM_VERSION,
                cameras=cams,
                ribbon=ribbon,
                floor_style=floor_style,
                seed=self.seed,
                supersample=int(supersample),
                blur_sigma=float(blur_sigma),
                wall_y_cm=WALL_Y_CM,
            ),
            sort_keys=True,
            default=repr,
        )

    @property
    def rebuild_args(self) -> dict:
        """The constructor's arguments except ``background_store``: ``SimRig(**rig.rebuild_args)``
        is the same rig (another process can render its frames, `service.sim.source.SimSource`)."""
        return dict(self._params)

    @property
    def frames_key(self) -> str:
        """Every parameter the frames and the truth depend on, as canonical JSON (with
        `SIM_VERSION`; a store adds the renderer's code): the key of a stored loop."""
        return json.dumps(dict(version=SIM_VERSION, frames=self._params), sort_keys=True, default=repr)

    # ------------------------------------------------------------------ geometry of the view

    def _lay_ribbon(self, spec: dict, mode: str) -> Ribbon:
        if mode not in ("auto", "spec"):
            raise ValueError(f"ribbon_start must be 'auto' or 'spec', got {mode!r}")
        ribbon = Ribbon.from_spec(spec)
        if mode == "spec":
            return ribbon
        cam = self.left_camera
        start = ribbon.start_cm
        for _ in range(400):  # 5 cm steps, up to 20 m
            laid = Ribbon.from_spec({**ribbon.spec(), "start_cm": start})
            near_end = np.vstack(
                [laid.edge_points_cm(across_cm=a)[:1] for a in (-laid.width_cm / 2, laid.width_cm / 2)]
            )
            _, v, z = cam.project(near_end)
            if np.all(z > 0) and np.all(v <= cam.height - 1 - 4.0):
                return laid
            start = 5.0 * (math.floor(start / 5.0) + 1)
        raise ValueError("the ribbon's near end is nowhere in the left view with this pose")

    def ball_positions(self, index: int) -> np.ndarray:
        """(N, 2) ball-centre floor positions ``(x_cm, y_cm)`` at frame ``index``."""
        t = index / self.fps
        out = np.empty((len(self._lanes), 2))
        diameter = 2 * self.radius_cm + GAP_CM
        for k, lane in enumerate(self._lanes):
            waves = np.sin(self._freq[k] * t + self._phase[k])  # (axis, 2)
            w = self._weight[k, :, 0]
            q = 0.5 * (1.0 + w * waves[:, 0] + (1.0 - w) * waves[:, 1])  # [0, 1] per axis
            y = lane.y_lo + (lane.y_hi - lane.y_lo) * q[1]
            if lane.slots == 1:  # alone in its band: roam the whole visible width at this depth
                lo, hi = self._room.x_bounds(y)
            else:  # side by side: fixed slots `diameter` apart inside the band's common range
                slack = (lane.x_hi - lane.x_lo - (lane.slots - 1) * diameter) / lane.slots
                lo = lane.x_lo + lane.slot * (diameter + slack)
                hi = lo + slack
            out[k] = (lo + (hi - lo) * q[0], y)
        return out

    # ------------------------------------------------------------------ frames

    def truth(self, index: int) -> tuple[TruthObject, ...]:
        """The balls at frame ``index``: ids 1..N, ground distance from the left camera's foot point."""
        return tuple(
            TruthObject(
                id=k + 1,
                label="ball",
                distance_m=float(math.hypot(x, y)) / 100.0,
                x_cm=float(x),
                y_cm=float(y),
                radius_cm=self.radius_cm,
            )
            for k, (x, y) in enumerate(self.ball_positions(index))
        )

    def spheres(self, index: int) -> list[Sphere]:
        """The render primitives of frame ``index``'s balls."""
        return [
            Sphere(centre_cm=(x, y, self.radius_cm), radius_cm=self.radius_cm, colour_bgr=BALL_BGR)
            for x, y in self.ball_positions(index)
        ]

    def pair(self, index: int) -> tuple[np.ndarray, np.ndarray, tuple[TruthObject, ...]]:
        """Frame ``index`` (any integer ≥ 0): left and right H×W×3 uint8 BGR views and the truth.

        Deterministic: the same index always gives the same images and truth.
        """
        if int(index) != index or index < 0:
            raise ValueError(f"frame index must be a non-negative integer, got {index!r}")
        index = int(index)
        if self.loop_frames:  # periodic: the same scene and noise one loop later
            index %= self.loop_frames
        truth = self.truth(index)
        spheres = [
            Sphere(centre_cm=(o.x_cm, o.y_cm, o.radius_cm), radius_cm=o.radius_cm, colour_bgr=BALL_BGR) for o in truth
        ]
        yaws = self.yaws(index)
        if yaws != (0.0, 0.0):
            return self._turned_pair(index, yaws, spheres, truth)
        left, left_changed = self._renderers[0].render_regions(spheres)
        right, right_changed = self._renderers[1].render_regions(spheres)
        if self.degrade:
            rng = np.random.default_rng([self.seed, index])
            left = self._streams[0](left, left_changed, rng)
            if self.row_shift_px:  # the whole view moves: degrade all of it
                right = self._degrader(right, rng, row_shift_px=self.row_shift_px)
            else:
                right = self._streams[1](right, right_changed, rng)
        elif self.row_shift_px:
            right = _shift_rows(right, self.row_shift_px)
        return left, right, truth

    def yaws(self, index: int) -> tuple[float, float]:
        """The rig's yaw (rad) when frame ``index``'s left and right views are taken (0, 0: still)."""
        if self.schedule is None:
            return 0.0, 0.0
        t = (index % self.loop_frames if self.loop_frames else index) / self.fps
        return self.schedule.yaw(t), self.schedule.yaw(t + self.skew_ns * 1e-9)

    def _turned_pair(self, index: int, yaws, spheres, truth):
        """Frame ``index`` of the turning rig: each view from the rig turned as at its capture time,
        the truth in the left view's frame."""
        if self._turned is None:
            args = dict(self._turn_args)
            static = self._static_scene(args.pop("floor_style"))
            self._turned = TurnedViews(self.cameras, static, max_yaw_rad=self.schedule.max_yaw_rad, **args)
        views = [self._turned.render(k, yaw, spheres) for k, yaw in enumerate(yaws)]
        if self.degrade:
            rng = np.random.default_rng([self.seed, index])
            views = [self._degrader(v, rng, row_shift_px=self.row_shift_px if k else 0.0) for k, v in enumerate(views)]
        elif self.row_shift_px:
            views[1] = _shift_rows(views[1], self.row_shift_px)
        return views[0], views[1], turned_truth(truth, yaws[0])

    def ribbon_image(self, *, degrade: bool | None = None) -> np.ndarray:
        """The left view of the empty floor with the ribbon (H×W×3 uint8 BGR), for the table builder.

        ``degrade``: apply the webcam degradation (default: as the rig's frames).
        """
        image = self._renderers[0].render([])
        if self.degrade if degrade is None else degrade:
            image = self._degrader(image, np.random.default_rng([self.seed, 0x41BB]))
        return image

    def ribbon_spec(self) -> dict:
        """The ribbon as the table builder reads it: ``start_cm, width_cm, first, stripes_cm``."""
        if self._ribbon is None:
            raise ValueError("this SimRig has no ribbon")
        spec = self._ribbon.spec()
        return {k: spec[k] for k in ("start_cm", "width_cm", "first", "stripes_cm")}

    def intrinsics(self) -> dict:
        """``f_px, cx, cy, width, height, baseline_cm`` of the (ideal, rectified) rig."""
        cam = self.left_camera
        return dict(
            f_px=cam.f_px, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height, baseline_cm=self.baseline_cm
        )

    def calibration(self):
        """The rig's `service.calib.calibration.StereoCalibration` (distortion-free, already rectified)."""
        from service.calib.calibration import ideal_calibration  # local: keep sim importable on its own

        i = self.intrinsics()
        return ideal_calibration(
            f_px=i["f_px"], baseline_cm=i["baseline_cm"], width=i["width"], height=i["height"], cx=i["cx"], cy=i["cy"]
        )

    @property
    def cameras(self) -> tuple[PinholeCamera, PinholeCamera]:
        """(left, right) cameras."""
        return self.left_camera, self.right_camera

    def ball_region(self) -> dict:
        """Where the balls roam: ``y_cm`` (min, max) of the ball centres and the number of ``bands``."""
        if not self._lanes:
            return {"y_cm": None, "bands": 0}
        return {
            "y_cm": (min(lane.y_lo for lane in self._lanes), max(lane.y_hi for lane in self._lanes)),
            "bands": len({lane.y_lo for lane in self._lanes}),
        }


def _check_counts_and_range(balls, seed, fps, distance_range_m) -> tuple[float, float]:
    """ValueError for a bad ball count, seed, frame rate or distance range; the range (near, far), m."""
    if int(balls) != balls or balls < 0:
        raise ValueError(f"balls must be a non-negative integer, got {balls!r}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    d_lo, d_hi = (float(d) for d in distance_range_m)
    if not (0 < d_lo < d_hi):
        raise ValueError(f"distance_range_m must be (near, far) with 0 < near < far, got {distance_range_m!r}")
    return d_lo, d_hi


def _shift_rows(image: np.ndarray, shift_px: float) -> np.ndarray:
    return _blur_shift(image, 0.0, shift_px)
