"""Fiducial markers (AprilTag, ArUco) found in the rectified pair and measured twice.

`cv2.aruco` finds a marker's id and its four corners in the left rectified view; the corners are
refined as the crossings of the square's sides (`refine_edges`, a numba kernel), each matched along
its row in the right view over the search range and refined there alike, which gives its
disparity: the corners are triangulated and the square's centre placed by stereo. The printed
side (``size_cm``) gives a second range by PnP (``cv2.solvePnP`` IPPE_SQUARE). The two are
combined by their expected errors, and a disagreement beyond them is flagged (a misprinted size,
a bad calibration). The marker's facing (its normal) comes from the PnP pose, the one of IPPE's
two solutions that agrees best with the stereo corners.

`MarkerDetector.detect` scans the whole left view every ``scan_every`` pairs and, in between, only
the markers it saw last (the detector's cost is mostly the contours of a busy scene): a marker
that moved little is re-fitted at its last corners and its cells checked against its own code; one
that moved more, or does not check, is looked for by `cv2.aruco` in its neighbourhood.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import cv2
import numpy as np

from service.core.model import MarkerEstimate
from service.detect import marker_kernels as _kernels

__all__ = [
    "LABEL",
    "DICTIONARIES",
    "Marker",
    "MarkerDetector",
    "dictionary_size",
    "marker_estimate",
    "marker_image",
    "refine_edges",
    "warm_kernels",
    "size_range",
    "stereo_corners",
]

# config name → cv2.aruco dictionary id
DICTIONARIES = {
    "apriltag_36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "apriltag_36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "apriltag_25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "apriltag_16h5": cv2.aruco.DICT_APRILTAG_16h5,
    "aruco_original": cv2.aruco.DICT_ARUCO_ORIGINAL,
    "aruco_mip_36h12": cv2.aruco.DICT_ARUCO_MIP_36h12,
    **{f"{n}x{n}_{k}": getattr(cv2.aruco, f"DICT_{n}X{n}_{k}") for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)},
}

LABEL = "marker"  # the objects' label
MIN_SIDE_PX = 12.0  # shorter sides are not looked for (a 20 px marker turned 50° is 13 px wide)
# a corner's error on a webcam frame, px: the sides' crossing (`refine_edges`) for the size range
# (renders: 0.1–0.3 px on 20–40 px squares), and the disparity's (the four corners' mean)
SIZE_SIGMA_PX = 0.25
DISPARITY_SIGMA_PX = 0.1
AGREE_SIGMAS = 4.0  # stereo and size ranges farther apart than this many expected errors disagree
AGREE_MIN_FRACTION = 0.03  # ... and farther than 3 % of the range
ROW_TOLERANCE_PX = 2.0  # a corner's row in the right view vs the left (rectified: equal)
ROI_MARGIN = 0.25  # a tracked marker's search window: its bbox grown by this fraction (and 6 px)
TRACK_MIN_SIZE = 0.6  # ... looking for squares of this fraction of its size at least
LOST_AFTER = 2  # pairs a tracked marker may be missed in its window before it is forgotten
FOLLOW_MAX_ERRORS = 2  # a tracked marker re-fitted at its last corners: at most this many cells wrong
FOLLOW_CONTRAST = 12.0  # ... its white and black cells' means this many grey levels apart at least
MATCH_HALF = 5  # a corner's patch: 11 × 11 px
MATCH_MIN_SCORE = 0.8  # its normalised correlation with the right view at the match
PLANE_TOLERANCE_PX = 0.5  # corners' disparities: d0 + d2 vs d1 + d3 (equal on a plane seen square-on)


def dictionary_size(name: str) -> int:
    """How many markers the dictionary ``name`` has (ValueError for an unknown name)."""
    if name not in DICTIONARIES:
        raise ValueError(f"unknown marker dictionary {name!r} (known: {', '.join(DICTIONARIES)})")
    return int(cv2.aruco.getPredefinedDictionary(DICTIONARIES[name]).bytesList.shape[0])


def marker_image(name: str, marker_id: int, *, pixels_per_bit: int = 16, border_bits: int = 2) -> np.ndarray:
    """The printable marker ``marker_id`` of ``name`` (uint8, black square in a white margin).

    The black square (what ``size_cm`` measures) is ``bits + 2`` cells of ``pixels_per_bit`` px;
    the white margin ``border_bits`` cells.
    """
    d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[name])
    cells = int(d.markerSize) + 2
    square = cv2.aruco.generateImageMarker(d, int(marker_id), cells * pixels_per_bit)
    m = border_bits * pixels_per_bit
    return cv2.copyMakeBorder(square, m, m, m, m, cv2.BORDER_CONSTANT, value=255)


@dataclass(frozen=True)
class Marker:
    """One marker measured (rectified left camera frame: x right, y down, z forward, cm).

    ``corners``: (4, 2) float32 px in the left view, cv2.aruco's order (the printed top-left, then
    clockwise); ``centre_cm``: the square's centre (from the range used); ``range_cm``: its
    distance from the left optical centre; ``stereo_cm`` / ``size_cm_range``: the two ranges
    (None: not measured); ``source``: "stereo", "size" or "both" (combined, agreeing);
    ``agree``: whether the two agree (None: only one); ``normal``: unit normal out of the printed
    face (towards the camera); ``size_cm``: the printed side used.
    """

    marker_id: int
    corners: np.ndarray = field(repr=False)
    u: float
    v: float
    centre_cm: tuple[float, float, float]
    range_cm: float
    sigma_cm: float
    stereo_cm: float | None
    size_cm_range: float | None
    source: str
    agree: bool | None
    normal: tuple[float, float, float]
    size_cm: float
    side_px: float


def _params(min_perimeter_rate: float) -> cv2.aruco.DetectorParameters:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementWinSize = 3
    p.cornerRefinementMinAccuracy = 0.01
    p.cornerRefinementMaxIterations = 50
    # one threshold window: markers of 12–300 px all have a dark border several px wide at 15
    p.adaptiveThreshWinSizeMin = 15
    p.adaptiveThreshWinSizeMax = 15
    p.adaptiveThreshWinSizeStep = 10
    # a cell's bit read from its middle 40 % on an 8 px cell (cv2: 74 % on 4 px): small blurred or
    # dim squares' bits survive (bench_markers' blur and dim renders, three rigs, cv2.aruco alone:
    # 250 → 264 of 288 found, no wrong id)
    p.perspectiveRemovePixelPerCell = 8
    p.perspectiveRemoveIgnoredMarginPerCell = 0.3
    p.minMarkerPerimeterRate = float(min_perimeter_rate)
    p.maxMarkerPerimeterRate = 4.0
    p.polygonalApproxAccuracyRate = 0.05
    return p


def refine_edges(grey: np.ndarray, corners: np.ndarray, *, reach_px: float = 3.0) -> np.ndarray:
    """The square's corners as the crossings of its four sides, each side a line fitted through
    the points where the dark-to-light step across it is half-way (sampled between its corners'
    fifths, ``reach_px`` either side). A blurred corner's own refinement leans into the dark
    square (a 20–40 px square comes out 1–2 % small); the sides' middles do not. ``corners``
    (4, 2) px in order around the square; returned as float32 (4, 2) (the input when a side
    cannot be fitted, or a crossing lies over 2 px away). Kernel: `marker_kernels.side_crossings`.
    """
    c = np.ascontiguousarray(corners, np.float64).reshape(4, 2)
    out, _ = _kernels.side_crossings(grey, c, float(reach_px), 20.0, 2.0)
    return out.astype(np.float32)


def warm_kernels() -> None:
    """Load (or compile, once) the corner and matching kernels now rather than on the first marker."""
    image = np.full((40, 40), 220, np.uint8)
    image[10:30, 10:30] = 30
    corners = refine_edges(image, np.array([[10, 10], [29, 10], [29, 29], [10, 29]], np.float32))
    _kernels.row_match(image, image, corners.astype(np.float64), MATCH_HALF, 8, MATCH_MIN_SCORE)
    _kernels.follow(image, corners.astype(np.float64), np.ones((6, 6), np.uint8), 3.0, 20.0, 2.0, FOLLOW_CONTRAST)


def stereo_corners(
    left: np.ndarray, right: np.ndarray, *, focal_px: float, baseline_cm: float, cx: float, cy: float
) -> np.ndarray | None:
    """The corners triangulated, (4, 3) cm in the left camera frame (None: a corner's disparity ≤ 0
    or its rows differ by more than `ROW_TOLERANCE_PX`).

    ``left``, ``right``: (4, 2) px of the same corners in the rectified views.
    """
    left = np.asarray(left, np.float64).reshape(4, 2)
    right = np.asarray(right, np.float64).reshape(4, 2)
    d = left[:, 0] - right[:, 0]
    if np.any(d <= 0.05) or np.any(np.abs(left[:, 1] - right[:, 1]) > ROW_TOLERANCE_PX):
        return None
    z = focal_px * baseline_cm / d
    x = (left[:, 0] - cx) * z / focal_px
    y = (left[:, 1] - cy) * z / focal_px
    return np.column_stack([x, y, z])


def _object_points(size: float) -> np.ndarray:
    h = 0.5 * size
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], np.float64)


def size_range(corners: np.ndarray, size_cm: float, *, focal_px: float, cx: float, cy: float):
    """IPPE_SQUARE's poses of a square of side ``size_cm`` seen at ``corners`` (rectified, no
    distortion): a list of ``(centre_cm (3,), normal (3,), reprojection error px)``, best first
    (normals out of the printed face, towards the camera)."""
    k = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        _object_points(size_cm),
        np.asarray(corners, np.float64).reshape(4, 1, 2),
        k,
        None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    out = []
    for i in range(int(n)):
        # the rotation's third column (Rodrigues' formula in plain floats: cv2.Rodrigues and a 3×3
        # array cost more than the PnP itself)
        kx, ky, kz = np.ravel(rvecs[i]).tolist()
        theta = math.sqrt(kx * kx + ky * ky + kz * kz)
        if theta < 1e-12:
            normal = (0.0, 0.0, 1.0)
        else:
            kx, ky, kz = kx / theta, ky / theta, kz / theta
            c, s = math.cos(theta), math.sin(theta)
            normal = ((1.0 - c) * kx * kz + s * ky, (1.0 - c) * ky * kz - s * kx, c + (1.0 - c) * kz * kz)
        out.append((tvecs[i].reshape(3), np.array(normal), float(np.ravel(errs)[i]) if errs is not None else 0.0))
    return out


@dataclass
class _Track:
    bbox: tuple[int, int, int, int]
    corners: np.ndarray | None = None  # (4, 2) px where it was last seen
    missed: int = 0


class MarkerDetector:
    """Markers of one dictionary in rectified pairs (see the module docstring).

    Parameters
    ----------
    dictionary : str
        A name of `DICTIONARIES` (``apriltag_36h11`` default).
    size_cm : float
        Printed side of the black square, cm (0: unknown, stereo range only).
    sizes_cm : mapping of int to float, optional
        Per-id sides overriding ``size_cm``.
    focal_px, cx, cy, baseline_cm : float
        The rectified left camera and the baseline.
    max_disparity : int
        How far left of a corner the right view is searched (px).
    scan_every : int
        Scan the whole left view every this many pairs (1: every pair); in between, only around
        the markers seen.
    """

    def __init__(
        self,
        *,
        dictionary: str = "apriltag_36h11",
        size_cm: float = 0.0,
        sizes_cm: Mapping[int, float] | None = None,
        focal_px: float,
        cx: float,
        cy: float,
        baseline_cm: float,
        max_disparity: int,
        scan_every: int = 1,
    ) -> None:
        if dictionary not in DICTIONARIES:
            raise ValueError(f"unknown marker dictionary {dictionary!r} (known: {', '.join(DICTIONARIES)})")
        if not (math.isfinite(size_cm) and size_cm >= 0):
            raise ValueError(f"size_cm must be ≥ 0, got {size_cm!r}")
        if int(scan_every) < 1:
            raise ValueError(f"scan_every must be ≥ 1, got {scan_every!r}")
        self.dictionary = dictionary
        self.size_cm = float(size_cm)
        self.sizes_cm = {int(k): float(v) for k, v in (sizes_cm or {}).items()}
        self.focal_px, self.cx, self.cy = float(focal_px), float(cx), float(cy)
        self.baseline_cm = float(baseline_cm)
        self.max_disparity = int(max_disparity)
        self.scan_every = int(scan_every)
        self._dict = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
        self._detector = cv2.aruco.ArucoDetector(self._dict, _params(0.1))
        self._rate = None
        self._pairs = 0
        self._tracks: dict[int, _Track] = {}
        self._bits: dict[int, np.ndarray] = {}

    @classmethod
    def on(cls, rect, max_disparity: int, **options) -> "MarkerDetector":
        """A detector for the rectified rig ``rect`` (`service.calib.calibration.Rectification`)
        searching its right views over the matcher's range ``max_disparity`` (a marker nearer
        than the stereo range is ranged by its size alone); ``options``: ``dictionary``,
        ``size_cm``, ``sizes_cm``, ``scan_every``."""
        return cls(
            focal_px=rect.focal_px,
            cx=rect.cx,
            cy=rect.cy,
            baseline_cm=rect.baseline_cm,
            max_disparity=int(max_disparity),
            **options,
        )

    def reset(self) -> None:
        """Forget the tracked markers (the next pair is scanned whole)."""
        self._pairs = 0
        self._tracks = {}

    # -- finding ----------------------------------------------------------------------------------

    def _find(
        self, grey: np.ndarray, x0: int = 0, y0: int = 0, min_side: float = MIN_SIDE_PX
    ) -> tuple[list[int], list[np.ndarray]]:
        """(ids, corners (4, 2) float32 in ``grey``'s parent image) of the markers in ``grey``
        whose sides average ``min_side`` px at least."""
        h, w = grey.shape[:2]
        if h < 2 * MIN_SIDE_PX or w < 2 * MIN_SIDE_PX:
            return [], []
        rate = min(4.0, 4.0 * min_side / max(h, w))
        if rate != self._rate:
            self._detector.setDetectorParameters(_params(rate))
            self._rate = rate
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None:
            return [], []
        out_c = []
        for c in corners:
            c = c.reshape(4, 2).astype(np.float32)
            c[:, 0] += x0
            c[:, 1] += y0
            out_c.append(c)
        return [int(i) for i in ids.ravel()], out_c

    def _find_left(self, grey: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        full = self._pairs % self.scan_every == 0 or self.scan_every == 1
        self._pairs += 1
        if full:
            ids, corners = self._find(grey)
        else:
            ids, corners, seen = [], [], set()
            h, w = grey.shape[:2]
            for marker_id, track in self._tracks.items():
                c = self._follow(grey, marker_id, track.corners)
                if c is not None:
                    seen.add(marker_id)
                    ids.append(marker_id)
                    corners.append(c)
                    continue
                x0, y0, x1, y1 = track.bbox
                bw, bh = x1 - x0, y1 - y0
                gx, gy = int(ROI_MARGIN * bw) + 6, int(ROI_MARGIN * bh) + 6
                x0, y0, x1, y1 = max(0, x0 - gx), max(0, y0 - gy), min(w, x1 + gx), min(h, y1 + gy)
                # only squares of about its size (the contours of smaller things are not looked at)
                smallest = max(MIN_SIDE_PX, TRACK_MIN_SIZE * 0.5 * (bw + bh))
                for i, c in zip(*self._find(grey[y0:y1, x0:x1], x0, y0, smallest)):
                    if i not in seen:
                        seen.add(i)
                        ids.append(i)
                        corners.append(c)
        self._track(ids, corners, full)
        return ids, corners

    def _follow(self, grey: np.ndarray, marker_id: int, corners: np.ndarray | None) -> np.ndarray | None:
        """A tracked marker that has moved little (≤ 2 px a corner) found without a scan: its
        sides re-fitted from its last corners (`refine_edges`), then its cells read through
        those corners and checked against its own code (`marker_kernels.cell_errors`: at most
        `FOLLOW_MAX_ERRORS` wrong, where another id's differ in 11 at least). None: not so found
        (its window is then scanned)."""
        if corners is None:
            return None
        bits = self._bits.get(marker_id)
        if bits is None:
            bits = cv2.aruco.Dictionary.getBitsFromByteList(
                self._dict.bytesList[marker_id : marker_id + 1], int(self._dict.markerSize)
            )
            self._bits[marker_id] = bits
        out, errors = _kernels.follow(grey, corners, bits, 3.0, 20.0, 2.0, FOLLOW_CONTRAST)
        if errors > FOLLOW_MAX_ERRORS:
            return None
        return out.astype(np.float32)

    def _track(self, ids: list[int], corners: list[np.ndarray], full: bool) -> None:
        for i, c in zip(ids, corners):
            xs, ys = zip(*c.tolist())  # plain floats: numpy on 4 points costs more than the sums
            bbox = (math.floor(min(xs)), math.floor(min(ys)), math.ceil(max(xs)) + 1, math.ceil(max(ys)) + 1)
            self._tracks[i] = _Track(bbox, np.ascontiguousarray(c, np.float64))
        for i in list(self._tracks):
            if i not in ids:
                self._tracks[i].missed += 1
                if full or self._tracks[i].missed > LOST_AFTER:
                    del self._tracks[i]

    def _match_right(self, right: np.ndarray, left_grey: np.ndarray, corners: np.ndarray) -> np.ndarray | None:
        """The four corners found again in the right view: each corner's patch of the left view
        matched along its row over the search range (normalised correlation, the peak to a
        parabola's vertex: `marker_kernels.row_match`), then refined as the left ones are (`refine_edges`). None when
        a corner has no clear match or the four disparities do not lie on a plane."""
        out, found = _kernels.row_match(
            left_grey, right, np.ascontiguousarray(corners, np.float64), MATCH_HALF, self.max_disparity, MATCH_MIN_SCORE
        )
        if not found:
            return None
        refined = refine_edges(right, out)
        d = corners[:, 0] - refined[:, 0]  # (``corners``: the left view's, edge-refined)
        if abs(d[0] + d[2] - d[1] - d[3]) > max(PLANE_TOLERANCE_PX, 0.1 * float(np.abs(d).mean())):
            return None
        return refined

    # -- measuring --------------------------------------------------------------------------------

    def detect(self, left: np.ndarray, right: np.ndarray) -> list[Marker]:
        """The markers of the rectified grey pair ``left``, ``right`` (H×W uint8), measured."""
        if left.ndim != 2 or right.shape != left.shape or left.dtype != np.uint8:
            raise ValueError(f"markers need two H×W uint8 views of one shape, got {left.shape} and {right.shape}")
        ids, corners = self._find_left(left)
        out = []
        for marker_id, c in zip(ids, corners):
            m = self._measure(marker_id, c, left, right)
            if m is not None:
                out.append(m)
        return out

    def _measure(self, marker_id: int, corners: np.ndarray, left: np.ndarray, right: np.ndarray) -> Marker | None:
        f, cx, cy, b = self.focal_px, self.cx, self.cy, self.baseline_cm
        c = corners.tolist()  # plain floats: a 3-vector numpy operation costs microseconds
        if not all(math.isfinite(x) for xy in c for x in xy):
            return None
        side_px = 0.25 * sum(math.dist(c[k], c[(k + 1) % 4]) for k in range(4))
        size = self.sizes_cm.get(marker_id, self.size_cm)
        # stereo: the corners matched in the right view, triangulated (one kernel for the lot)
        edges, st, stereo_ok, u, v = _kernels.measure_square(
            left,
            right,
            np.ascontiguousarray(corners, np.float64),
            3.0,
            20.0,
            2.0,
            MATCH_HALF,
            self.max_disparity,
            MATCH_MIN_SCORE,
            PLANE_TOLERANCE_PX,
            ROW_TOLERANCE_PX,
            f,
            b,
            cx,
            cy,
        )
        stereo_c = stereo_t = None
        if stereo_ok:
            sx, sy, sz, d, nsx, nsy, nsz = st.tolist()
            stereo_c = st[:3]
            rs = math.hypot(sx, sy, sz)
            stereo_t = ((nsx, nsy, nsz), rs, rs * DISPARITY_SIGMA_PX / d)
        # size: PnP with the printed side (a unit side when unknown: the facing only)
        poses = size_range(edges, size if size > 0 else 1.0, focal_px=f, cx=cx, cy=cy)
        if not poses:
            return None
        pose = poses[0]
        if stereo_t is not None and len(poses) > 1:
            nsx, nsy, nsz = stereo_t[0]  # out of the face: towards the camera (its length does not matter)
            pose = max(poses, key=lambda p: float(p[1][0] * nsx + p[1][1] * nsy + p[1][2] * nsz))
        nx, ny, nz = pose[1].tolist()
        n_len = max(1e-9, math.hypot(nx, ny, nz))
        size_t = None
        if size > 0:
            r = math.hypot(*pose[0].tolist())
            size_t = (pose[0], r, r * SIZE_SIGMA_PX * math.sqrt(2.0) / max(1.0, side_px))
        agree = None
        if stereo_t is not None and size_t is not None:
            rs, ss = stereo_t[1], stereo_t[2]
            rp, sp = size_t[1], size_t[2]
            gap = abs(rs - rp)
            agree = gap <= max(AGREE_SIGMAS * math.hypot(ss, sp), AGREE_MIN_FRACTION * rs)
            if agree:
                ws, wp = 1.0 / ss**2, 1.0 / sp**2
                centre = (ws * stereo_c + wp * size_t[0]) / (ws + wp)
                sigma = 1.0 / math.sqrt(ws + wp)
                source = "both"
            elif ss <= sp:  # the one expected to be nearer the truth, flagged
                centre, sigma, source = stereo_c, ss, "stereo"
            else:
                centre, sigma, source = size_t[0], sp, "size"
        elif stereo_t is not None:
            centre, sigma, source = stereo_c, stereo_t[2], "stereo"
        elif size_t is not None:
            centre, sigma, source = size_t[0], size_t[2], "size"
        else:
            return None
        cx_, cy_, cz_ = (float(x) for x in centre)
        return Marker(
            marker_id=int(marker_id),
            corners=corners,
            u=float(u),
            v=float(v),
            centre_cm=(cx_, cy_, cz_),
            range_cm=math.hypot(cx_, cy_, cz_),
            sigma_cm=float(sigma),
            stereo_cm=None if stereo_t is None else stereo_t[1],
            size_cm_range=None if size_t is None else size_t[1],
            source=source,
            agree=agree,
            normal=(nx / n_len, ny / n_len, nz / n_len),
            size_cm=float(size),
            side_px=side_px,
        )


def marker_estimate(marker: Marker, geometry=None, *, object_id: int) -> MarkerEstimate:
    """The published object of ``marker`` (metres, radians).

    With the floor known (``geometry``: `service.core.geometry.RigGeometry`) ``distance_m`` /
    ``bearing_rad`` / ``forward_m`` / ``lateral_m`` are on the floor from the point below the
    left camera to the point below the marker's centre, and ``yaw_rad`` is the face's turn about
    the vertical; without, the same in the camera's own horizontal plane (x right, z forward).
    ``confidence``: 1 − 5 × the range's expected relative error, halved when the two ranges disagree.
    """
    x, y, z = marker.centre_cm
    nx, ny, nz = marker.normal
    height = None
    if geometry is not None:
        wx, wy, height = geometry.camera_to_world_point(x, y, z)
        m = geometry.camera_to_world_rotation
        n = m @ np.array([nx, ny, nz])
        forward, lateral = wy, wx
        yaw = math.atan2(-float(n[0]), -float(n[1]))
    else:
        forward, lateral = z, x
        yaw = math.atan2(-nx, -nz)
    confidence = 1.0 - 5.0 * marker.sigma_cm / max(1e-9, marker.range_cm)
    if marker.agree is False:
        confidence *= 0.5
    return MarkerEstimate(
        id=int(object_id),
        label=LABEL,
        distance_m=math.hypot(forward, lateral) / 100.0,
        bearing_rad=math.atan2(lateral, forward),
        forward_m=forward / 100.0,
        lateral_m=lateral / 100.0,
        u=float(marker.u),
        v=float(marker.v),
        confidence=min(1.0, max(0.0, confidence)),
        source=marker.source,
        range_m=marker.range_cm / 100.0,
        stereo_m=None if marker.stereo_cm is None else marker.stereo_cm / 100.0,
        marker_id=int(marker.marker_id),
        yaw_rad=yaw,
        size_range_m=None if marker.size_cm_range is None else marker.size_cm_range / 100.0,
        agree=marker.agree,
        height_m=None if height is None else height / 100.0,
        side_m=marker.size_cm / 100.0 if marker.size_cm > 0 else None,
    )
