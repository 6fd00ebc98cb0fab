"""`ColourInputs`: a pair's colour detections and their fusion inputs, in tracked windows between
full-frame passes.

A full pass converts the whole left view to HSV and looks for every colour class everywhere
(`service.detect.colour.detect_colour`). In between (``scan_every`` > 1), only windows around the
objects of the previous pair are converted and searched: each object's bbox grown by its image
motion since the pair before (1.5× the shift, `WINDOW_MARGIN_PX` more; `UNKNOWN_SHIFT_PX` when
it has no predecessor), overlapping windows merged. The windows are unsure, and the same pair is
searched again in full, when

- a window has lost its object (no detection of its class has its centre there),
- an object comes within `EDGE_PX` of a window's side that is not the image's (it may be cut),
- an object moved more than `MAX_SHIFT_PX` between the two pairs before (the image moved a lot),
- the pair is not the next frame of the one before (a frame dropped, a cut, a new stream).

After an object was lost (a window's or a full pass's: not seen again near where it was, or fewer
of its class) the next ``scan_every`` pairs are searched in full too: an object hidden for a moment
(behind another, out of the view and back) is found again as soon as it shows. When the tracked
objects all move one way (the view pans), a band along the side the view brings things in from is
searched too (`ENTERING_PX` plus twice their shift): an object entering there is found at once.

A full pass runs every ``scan_every`` pairs whatever the windows say: an object entering the view
away from the tracked ones is found by the next full pass at the latest (``scan_every - 1`` pairs
late; within a window at once). Inside a window the detection is the whole view's
(`detect_colour(windows=)`: same coordinates, border rule and refinement), so the windowed passes
give the full pass's detections of the tracked objects; ``scan_every = 1`` is the full pass on
every pair, exactly as before windows existed. A windowed pass also searches each ball's rim match
(`fusion.rim_disparity`) first near its track's disparity in the previous pair (± `RIM_NEAR_PX`
and `RIM_NEAR_FRACTION` of it), the ball's whole range only when the minimum is not inside that.

The right view's HSV is converted only in the rectangle the balls' epipolar strips cover
(`ColourInputs._right_hsv`); the left view's, in a windowed pass, only in the windows (both
buffers are reused: stale elsewhere, read only there).
"""

from __future__ import annotations

import math

import numpy as np

from service.core.model import Detection
from service.daemon.colour_counts import ColourCounts, expected_radius_px, implied_radius_cm
from service.detect import chroma_kernels, hsv_kernels
from service.detect import colour as detect_mod
from service.detect.classes import ColourClass
from service.fusion import estimate as fusion
from service.fusion.depth import measure_roi
from service.stereo.interpolation import LazyMap

WINDOW_MARGIN_PX = 12  # a window's reach beyond its object's bbox, besides the object's motion
EDGE_PX = 5  # an object this close to a window's inner side may be cut by it (the blob's morphology
# reaches 4 px: `detect_colour`'s _MORPH_PAD; the rim match's ROI 3 px)
UNKNOWN_SHIFT_PX = 12  # the motion assumed for an object seen in one pair only
MAX_SHIFT_PX = 40  # an object moving more than this a pair: the image moved a lot, a full pass
ENTERING_MIN_SHIFT_PX = 2.0  # tracked objects all moving more than this a pair one way: the view pans
ENTERING_PX = 40  # the band searched along the side the view brings things in from, besides the shift
RIM_NEAR_PX, RIM_NEAR_FRACTION = 3.0, 0.08  # a windowed pass's rim match: ± this (px, and share of d)


class ColourInputs:
    """Colour detections and fusion inputs per pair (see the module docstring).

    Parameters
    ----------
    classes : sequence of ColourClass
    rect : Rectification
        The rectified rig (focal length, baseline, principal point).
    shape : (height, width)
    scan_every : int
        A full-frame pass every this many pairs (1: every pair), windows in between.
    chroma : bool
        With a pair's YUYV arrays, convert the views' colour again where it is read with each
        pixel's chroma interpolated (`service.detect.chroma_kernels`; the module docstring).
    """

    def __init__(self, classes, rect, shape: tuple[int, int], *, scan_every: int = 1, chroma: bool = False) -> None:
        if int(scan_every) < 1:
            raise ValueError(f"scan_every must be at least 1, got {scan_every!r}")
        self.classes = tuple(classes)
        self.class_by_label = {c.label: c for c in self.classes}
        self.rect = rect
        self.height, self.width = shape
        self.scan_every = int(scan_every)
        self.chroma = bool(chroma)
        self.passes = {"full": 0, "windowed": 0, "unsure": 0}  # pairs searched each way (unsure: redone in full)
        self.rim_searches = {"near": 0, "whole": 0}  # balls' rim matches near their track's disparity or not
        self._right_hsv_buf = self._left_hsv_buf = None
        self._left_bgr_buf = self._right_bgr_buf = None  # the views with interpolated chroma (chroma on)
        self._right_yuyv = None  # the right view's YUYV array this pair (chroma on), else None
        self.reset()

    def reset(self) -> None:
        """Forget the tracked objects: the next pair gets a full pass."""
        self._since_full = None  # pairs since the last full pass (None: none yet)
        self._lost_ago = None  # pairs since an object was last lost (None: never)
        self._frame = None  # the previous pair's frame index
        self._last: list[Detection] = []  # the previous pair's detections (all of detect_colour's)
        self._before: list[Detection] = []  # the pair's before that
        self._windowed = False  # whether this pair's detections came from windows
        self._rims: list[tuple[Detection, float]] = []  # the previous pair's balls and rim disparities

    # -- the left view's detections ----------------------------------------------------------

    def detect(
        self, left: np.ndarray, frame: int | None = None, yuyv: np.ndarray | None = None
    ) -> tuple[list[Detection], np.ndarray]:
        """The colour detections of the left view and its HSV (valid where they read it).
        ``yuyv``: the view's YUYV array, with ``chroma`` on (the colour converted again where read)."""
        windows = self._windows(frame)
        found = hsv = None
        if windows is not None:
            view = left if yuyv is None else self._interpolated(left, yuyv, windows)
            hsv = self._left_hsv(view, windows)
            found = detect_mod.detect_colour(view, self.classes, hsv=hsv, windows=windows)
            self._windowed = self._sure(found, windows, self._tracked)
            if self._windowed:
                self.passes["windowed"] += 1
                self._since_full += 1
            else:
                self.passes["unsure"] += 1
                found = None
        if found is None:
            self._windowed = False
            hsv = hsv_kernels.bgr_to_hsv(left, self._hsv_buffer(left))  # into the reused buffer
            found = detect_mod.detect_colour(left, self.classes, hsv=hsv)
            self.passes["full"] += 1
            self._since_full = 0
            if yuyv is not None and found:
                found = self._again_interpolated(left, yuyv, hsv, found)
        self._frame = frame
        if any(_nearest(d, found) is None for d in self._last) or any(
            sum(d.label == c.label for d in found) < sum(d.label == c.label for d in self._last) for c in self.classes
        ):
            self._lost_ago = 0  # an object gone (or hidden): full passes a while, it may come back
        elif self._lost_ago is not None:
            self._lost_ago += 1
        self._before, self._last = self._last, list(found)
        return found, hsv

    def _again_interpolated(self, left, yuyv, hsv, found: list[Detection]) -> list[Detection]:
        """A full pass's detections found again in windows around them on the view with
        interpolated chroma (``hsv`` converted again there); the first ones if that is unsure."""
        rects = [_grown(d.bbox, WINDOW_MARGIN_PX, WINDOW_MARGIN_PX, self.width, self.height) for d in found]
        windows = merged(rects)
        view = self._interpolated(left, yuyv, windows)
        for x0, y0, x1, y1 in windows:
            hsv_into(view, hsv, x0, y0, x1, y1)
        again = detect_mod.detect_colour(view, self.classes, hsv=hsv, windows=windows)
        tracked = [(d.label, tuple(r)) for d, r in zip(found, rects)]
        return again if self._sure(again, windows, tracked) else found

    def _interpolated(self, left: np.ndarray, yuyv: np.ndarray, windows) -> np.ndarray:
        """The left view with its colour converted again in the windows, chroma interpolated (a
        buffer reused every pair)."""
        buf = self._left_bgr_buf
        if buf is None or buf.shape != left.shape:
            buf = self._left_bgr_buf = np.empty_like(left)
        np.copyto(buf, left)
        for x0, y0, x1, y1 in windows:
            chroma_kernels.yuyv_to_bgr_interpolated(yuyv, x0, y0, x1, y1, buf)
        return buf

    def _windows(self, frame: int | None) -> list[tuple[int, int, int, int]] | None:
        """The windows of this pair, disjoint (None: a full pass is due)."""
        if self.scan_every <= 1 or self._since_full is None or self._since_full + 1 >= self.scan_every:
            return None
        if frame is None or self._frame is None or frame != self._frame + 1:
            return None
        if self._lost_ago is not None and self._lost_ago < self.scan_every:
            return None
        rects, shifts = [], []
        for det in self._last:
            shift = self._shift(det)
            if shift is not None and max(abs(shift[0]), abs(shift[1])) > MAX_SHIFT_PX:
                return None
            gx, gy = (UNKNOWN_SHIFT_PX,) * 2 if shift is None else (math.ceil(1.5 * abs(s)) for s in shift)
            rects.append(_grown(det.bbox, WINDOW_MARGIN_PX + gx, WINDOW_MARGIN_PX + gy, self.width, self.height))
            if shift is not None:
                shifts.append(shift)
        self._tracked = [(det.label, tuple(r)) for det, r in zip(self._last, rects)]
        return merged(rects + self._entering(shifts))

    def _entering(self, shifts) -> list[list[int]]:
        """Bands along the image's sides where the view brings new things in: when the tracked
        objects all move one way (the camera turning or moving), the side they move away from,
        as wide as twice their shift plus `ENTERING_PX`."""
        bands = []
        for axis, size in ((0, self.width), (1, self.height)):
            moves = [s[axis] for s in shifts]
            if not moves or not (
                all(m > ENTERING_MIN_SHIFT_PX for m in moves) or all(m < -ENTERING_MIN_SHIFT_PX for m in moves)
            ):
                continue
            step = _median(moves)
            reach = min(size, ENTERING_PX + math.ceil(2.0 * abs(step)))
            lo, hi = (0, reach) if step > 0 else (size - reach, size)  # moving right: new things on the left
            bands.append([lo, 0, hi, self.height] if axis == 0 else [0, lo, self.width, hi])
        return bands

    def _shift(self, det: Detection) -> tuple[float, float] | None:
        """``det``'s image motion from the pair before (its nearest detection of the class there)."""
        best = _nearest(det, self._before)
        return None if best is None else (det.u - best.u, det.v - best.v)

    def _sure(self, found: list[Detection], windows, tracked) -> bool:
        """Whether the windows saw all they had to: each tracked object ((label, its window) in
        ``tracked``) found again, nothing near a window's inner side."""
        for label, (x0, y0, x1, y1) in tracked:
            if not any(d.label == label and x0 <= d.u < x1 and y0 <= d.v < y1 for d in found):
                return False  # a track lost
        for det in found:
            bx0, by0, bx1, by1 = det.bbox
            win = next((w for w in windows if w[0] <= det.u < w[2] and w[1] <= det.v < w[3]), None)
            if (
                win is None
                or (win[0] > 0 and bx0 - EDGE_PX < win[0])
                or (win[1] > 0 and by0 - EDGE_PX < win[1])
                or (win[2] < self.width and bx1 + EDGE_PX > win[2])
                or (win[3] < self.height and by1 + EDGE_PX > win[3])
            ):
                return False
        return True

    def _left_hsv(self, left: np.ndarray, windows) -> np.ndarray:
        """HSV of the left view in the windows only (a buffer reused every pair, stale elsewhere)."""
        buf = self._hsv_buffer(left)
        for x0, y0, x1, y1 in windows:
            hsv_into(left, buf, x0, y0, x1, y1)
        return buf

    def _hsv_buffer(self, left: np.ndarray) -> np.ndarray:
        """The left view's HSV buffer (reused every pair: a full pass converts into it too)."""
        buf = self._left_hsv_buf
        if buf is None or buf.shape != left.shape:
            buf = self._left_hsv_buf = np.empty_like(left)
        return buf

    # -- the fusion inputs ---------------------------------------------------------------------

    def inputs(
        self,
        left: np.ndarray,
        right: np.ndarray,
        dense: LazyMap,
        geometry,
        counts: ColourCounts,
        frame: int | None = None,
        yuyv=None,
    ) -> tuple[list[Detection], list[fusion.ObjectInputs]]:
        """The colour detections of the left view (plausible ones) and their fusion inputs: a ball's
        disparity from its rim in both views, else (and for other kinds) from the dense map.
        ``geometry``: the floor in use (None: none); ``counts``: told of each blob's fate; ``yuyv``:
        (left, right) YUYV arrays of the views as they are here (each None when not: the view was
        rectified or warped), used with ``chroma`` on."""
        left_yuyv, self._right_yuyv = yuyv if self.chroma and yuyv is not None else (None, None)
        found, left_hsv = self.detect(left, frame, left_yuyv)
        dets = []
        for det in found:
            counts.add(det.label, "blobs")
            if self._plausible(det, geometry):
                dets.append(det)
            else:
                counts.add(det.label, "implausible", lambda det=det: self._implied_radius(det, geometry))
        # balls: disparity search ranges first, then the right view's HSV where they read it
        ranges = [
            self._ball_disparity_range(det, self.class_by_label[det.label], geometry)
            if self.class_by_label[det.label].kind == "ball"
            else None
            for det in dets
        ]
        right_hsv = self._right_hsv(right, dets, ranges) if any(r is not None for r in ranges) else None
        inputs: list[fusion.ObjectInputs] = []
        rims = []
        for det, search in zip(dets, ranges):
            klass = self.class_by_label[det.label]
            d = math.nan
            sigma_d = fusion.SIGMA_D_MAP_PX
            if klass.kind == "ball":
                d = self._rim_disparity(left_hsv, right_hsv, det, klass, search)
                if math.isfinite(d):
                    rims.append((det, d))
                rows = max(1.0, det.bbox[3] - det.bbox[1])
                sigma_d = max(0.12, 1.2 / math.sqrt(2.0 * rows))
            if not math.isfinite(d):
                r = self.rect
                m = measure_roi(dense(), det.bbox, focal_px=r.focal_px, baseline_cm=r.baseline_cm, cx=r.cx, cy=r.cy)
                d = m.disparity_px
                sigma_d = max(fusion.SIGMA_D_MAP_PX, m.spread_px)
            if not math.isfinite(d):
                counts.add(det.label, "no_stereo")
            inputs.append(
                fusion.ObjectInputs(
                    det,
                    kind=klass.kind,
                    radius_cm=klass.radius_cm,
                    on_floor=klass.on_floor,
                    disparity_px=d,
                    sigma_d_px=sigma_d,
                    detection_quality=det.score,
                )
            )
        self._rims = rims
        return dets, inputs

    def _rim_disparity(self, left_hsv, right_hsv, det: Detection, klass: ColourClass, search) -> float:
        """A ball's rim disparity (`fusion.rim_disparity`) in ``search`` (lo, hi); in a windowed pass
        first near its track's disparity in the previous pair (± `RIM_NEAR_PX` and `RIM_NEAR_FRACTION`
        of it), the whole range only when the minimum is not inside that."""
        lo, hi = search
        old = _nearest(det, [d for d, _ in self._rims]) if self._windowed else None
        if old is not None:
            before = next(d for o, d in self._rims if o is old)
            reach = RIM_NEAR_PX + RIM_NEAR_FRACTION * before
            near_lo, near_hi = max(lo, int(before - reach)), min(hi, int(math.ceil(before + reach)) + 1)
            if near_hi - near_lo < hi - lo:
                near = dict(min_disparity=near_lo, max_disparity=near_hi)
                d, _ = fusion.rim_disparity(left_hsv, right_hsv, det, klass, **near)
                if math.isfinite(d):
                    self.rim_searches["near"] += 1
                    return d
        self.rim_searches["whole"] += 1
        d, _ = fusion.rim_disparity(left_hsv, right_hsv, det, klass, min_disparity=lo, max_disparity=hi)
        return d

    def _plausible(self, det: Detection, geometry) -> bool:
        """A ball of known radius on the floor must look its size where it is (rejects specks of a
        colour-cast floor, and reflections): image radius within 0.6–1.6× the expected."""
        klass = self.class_by_label[det.label]
        if geometry is None or klass.kind != "ball" or not klass.radius_cm:
            return True
        expected = expected_radius_px(geometry, det.u, det.v, float(klass.radius_cm))
        if expected is None:
            return False
        measured = det.contact_v - det.v  # detect_colour: a ball's contact_v is v + its radius
        return 0.6 * expected <= measured <= 1.6 * expected

    @staticmethod
    def _implied_radius(det: Detection, geometry) -> float | None:
        """The radius (cm) of a ball on the floor that would look like this implausible blob (a hint)."""
        return None if geometry is None else implied_radius_cm(geometry, det.u, det.v, det.contact_v - det.v)

    def _ball_disparity_range(self, det: Detection, colour_class: ColourClass, geometry) -> tuple[int, int]:
        """Disparities where the object can be: around the floor model's prediction, else everything."""
        top = self.width // 2
        g = geometry
        if g is not None and colour_class.kind == "ball" and colour_class.radius_cm:
            centre = g.plane_point_at(float(det.u), float(det.v), float(colour_class.radius_cm))
            if centre is not None:
                _, _, z = g.world_to_pixel_point(*centre)
                if z > 0:
                    d = g.focal_px * g.baseline_cm / z
                    return max(0, int(d / 1.35) - 1), min(top, int(math.ceil(d * 1.35)) + 2)
        return 0, top

    def _right_hsv(self, right: np.ndarray, dets: list[Detection], ranges) -> np.ndarray:
        """HSV of the right view, converted only in the rectangles the balls' epipolar strips read
        (per ball: its bbox's rows plus `fusion.rim_disparity`'s margin; the columns its strip
        reads over its disparity range, plus the margin; overlapping ones merged); elsewhere stale.
        ``ranges``: (min, max) disparity per detection, None for non-balls. A buffer reused every
        pair: valid until the next call."""
        margin = 4  # rim_disparity's margin_px (3) + 1
        # rim_disparity reads right columns x0 - d_hi + 1 .. x1 - d_lo, d_lo = max(0, min - 1), d_hi <= max
        rects = [
            [
                max(0, int(b[0]) - margin - int(r[1])),
                max(0, int(b[1]) - margin),
                min(self.width, int(b[2]) + margin - max(0, int(r[0]) - 1)),
                min(self.height, int(b[3]) + margin),
            ]
            for b, r in ((d.bbox, r) for d, r in zip(dets, ranges) if r is not None)
        ]
        buf = self._right_hsv_buf
        if buf is None or buf.shape != right.shape:
            buf = self._right_hsv_buf = np.empty_like(right)
        view = right
        if self._right_yuyv is not None:  # the colour converted again there, chroma interpolated
            if self._right_bgr_buf is None or self._right_bgr_buf.shape != right.shape:
                self._right_bgr_buf = np.empty_like(right)
            view = self._right_bgr_buf
        for c0, lo, c1, hi in merged([r for r in rects if r[2] > r[0] and r[3] > r[1]]):
            if view is not right:
                chroma_kernels.yuyv_to_bgr_interpolated(self._right_yuyv, c0, lo, c1, hi, view)
            hsv_into(view, buf, c0, lo, c1, hi)
        return buf


def hsv_into(bgr: np.ndarray, hsv: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> None:
    """``hsv[y0:y1, x0:x1]`` = OpenCV's HSV of ``bgr[y0:y1, x0:x1]``, pixel for pixel
    (`service.detect.hsv_kernels.bgr_to_hsv_rect`: OpenCV's reference values; a cvtColor call costs
    ~40 µs of set-up a rectangle on a cold cache, the kernel what its pixels do). The rectangle is
    clipped to the views; ``hsv`` must be a C-contiguous buffer of ``bgr``'s shape."""
    if bgr.shape != hsv.shape or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8 or hsv.dtype != np.uint8:
        raise ValueError(f"hsv_into needs two H×W×3 uint8 arrays of one shape, got {bgr.shape} and {hsv.shape}")
    if not hsv.flags.c_contiguous:
        raise ValueError("hsv_into writes a C-contiguous buffer")
    x0, y0 = max(0, int(x0)), max(0, int(y0))
    x1, y1 = min(bgr.shape[1], int(x1)), min(bgr.shape[0], int(y1))
    if x1 <= x0 or y1 <= y0:
        return
    hsv_kernels.bgr_to_hsv_rect(bgr if bgr.flags.c_contiguous else np.ascontiguousarray(bgr), hsv, x0, y0, x1, y1)


def delivered_yuyv(pair, left: np.ndarray, right: np.ndarray):
    """(left, right) YUYV arrays of ``pair`` for the views ``left`` and ``right`` the processor
    reads, each None unless that view is the one delivered (not rectified, not warped); None when
    the pair has none."""
    if pair.yuyv is None:
        return None
    return (pair.yuyv[0] if left is pair.left else None, pair.yuyv[1] if right is pair.right else None)


def _grown(bbox, gx: int, gy: int, width: int, height: int) -> list[int]:
    """``bbox`` (x0, y0, x1, y1) grown by gx, gy px each side, inside the image."""
    x0, y0, x1, y1 = bbox
    return [max(0, int(x0) - gx), max(0, int(y0) - gy), min(width, int(x1) + gx), min(height, int(y1) + gy)]


def _nearest(det: Detection, others) -> Detection | None:
    """The detection of ``det``'s class in ``others`` nearest to it, if within reach (half its size
    and `MAX_SHIFT_PX`)."""
    best, dist = None, math.inf
    for old in others:
        if old.label == det.label:
            d = math.hypot(det.u - old.u, det.v - old.v)
            if d < dist:
                best, dist = old, d
    reach = MAX_SHIFT_PX + 0.5 * max(det.bbox[2] - det.bbox[0], det.bbox[3] - det.bbox[1])
    return best if dist <= reach else None


def _median(values) -> float:
    """``np.median`` of a short list of floats, exactly (its mean of the two middle values), without
    numpy's ~10 µs of dispatch."""
    ordered = sorted(float(x) for x in values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2.0


def merged(rects) -> list[tuple[int, int, int, int]]:
    """Rectangles (x0, y0, x1, y1) with the overlapping ones replaced by their bounding rectangle,
    until none overlap."""
    out = [list(r) for r in rects]
    joined = True
    while joined:
        joined = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    del out[j]
                    joined = True
                    break
            if joined:
                break
    return [tuple(r) for r in out]
