"""The ``range`` queryable: distance at a pixel or in a rectangle of the latest pair.

`parse_range_parameters` reads the query; `QueryMaps` keeps the latest pair's dense disparity with
the matcher's full options (the hot path leaves out CBMA's per-pixel refinement, a query puts it
back, once per pair); `answer` measures the rectangle and builds the reply message.
"""

from __future__ import annotations

import math
import re
import threading

import numpy as np

from service.core.memory import drop_library_text
from service.fusion.depth import measure_roi, parse_roi
from service.stereo import matcher as stereo
from service.wire.messages import range_reply

DEFAULT_SEARCH_PX = 8  # a pixel query's reach without a block grid (the OpenCV matchers)


def parse_range_parameters(text: str, shape: tuple[int, int]) -> tuple[str, tuple[int, int, int, int], float, float]:
    """Parse the ``range`` query: ``u=…;v=…`` (a pixel) or ``roi=x0,y0,x1,y1``.

    Returns ``(kind, roi, u, v)`` with the ROI clipped to a 5×5 window around a pixel query.
    Raises ValueError naming the problem (malformed, unknown key, out of the image).
    """
    height, width = shape
    if not isinstance(text, str) or not text.strip():
        raise ValueError("range query needs parameters: u=…;v=… or roi=x0,y0,x1,y1")
    params: dict[str, str] = {}
    for part in re.split(r"[;&]", text.strip()):
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"malformed range parameter {part!r}: expected key=value")
        key, value = part.split("=", 1)
        key = key.strip()
        if key in params:
            raise ValueError(f"range parameter {key!r} given twice")
        params[key] = value.strip()
    keys = set(params)
    if keys == {"u", "v"}:
        try:
            u, v = float(params["u"]), float(params["v"])
        except ValueError:
            raise ValueError(f"u and v must be numbers, got u={params['u']!r}, v={params['v']!r}") from None
        if not (math.isfinite(u) and math.isfinite(v)):
            raise ValueError(f"u and v must be finite, got u={params['u']!r}, v={params['v']!r}")
        if not (0 <= u <= width - 1 and 0 <= v <= height - 1):
            raise ValueError(
                f"pixel u={u:g}, v={v:g} is outside the {width}×{height} image "
                f"(0 ≤ u ≤ {width - 1}, 0 ≤ v ≤ {height - 1})"
            )
        ui, vi = int(round(u)), int(round(v))
        roi = (max(0, ui - 2), max(0, vi - 2), min(width, ui + 3), min(height, vi + 3))
        return "pixel", roi, u, v
    if keys == {"roi"}:
        x0, y0, x1, y1 = parse_roi(params["roi"])
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(
                f"roi {x0},{y0},{x1},{y1} is empty or outside the {width}×{height} image "
                f"(0 ≤ x0 < x1 ≤ {width}, 0 ≤ y0 < y1 ≤ {height})"
            )
        return "roi", (x0, y0, x1, y1), 0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)
    raise ValueError(f"range query takes u=…;v=… or roi=x0,y0,x1,y1, got keys {', '.join(sorted(keys)) or 'none'}")


class QueryMaps:
    """The dense disparity of the latest pair with the query's options, computed once per pair.

    The queryable runs in Zenoh's thread while the main thread processes the next pairs: the map
    is computed from the result's own rectified views, under a lock, and kept with its result.

    Parameters
    ----------
    method, max_disparity, window : matcher settings (`service.stereo.matcher.disparity`).
    hot_options, query_options : dict
        The matcher options of the hot path and of the queries; equal: the hot path's map serves.
    """

    def __init__(self, *, method: str, max_disparity: int, window: int, hot_options: dict, query_options: dict):
        self.method = method
        self.max_disparity = max_disparity
        self.window = window
        self.hot_options = hot_options
        self.query_options = query_options
        self._cache = None  # (result, dense) of the last pair asked for
        self._lock = threading.Lock()

    def dense(self, result) -> np.ndarray:
        """The dense disparity (float32 H×W, px) of ``result``'s pair with the query's options."""
        if self.hot_options == self.query_options or result.left_grey is None:
            return result.disparity
        with self._lock:
            cached = self._cache
            if cached is not None and cached[0] is result:
                return cached[1]
            first = self._cache is None
            dense = stereo.disparity(
                result.left_grey,
                result.right_grey,
                method=self.method,
                max_disparity=self.max_disparity,
                window=self.window,
                **self.query_options,
            )
            self._cache = (result, dense)
            if first:  # the refinement kernel was loaded just now (LLVM ran again)
                drop_library_text("libllvmlite")
            return dense


def answer(result, parameters: str, dense_of, *, rect, geometry, max_disparity: int | None = None) -> dict:
    """The reply to a ``range`` query on ``result`` (a `FrameResult`); ValueError if malformed.

    A pixel with no distance of its own (no matched block in its 5×5 neighbourhood) takes the
    distance of the nearest matched block within one block step (`search_px`), and says where
    (``measured_u``, ``measured_v``); with none there, or nearer than the search range, the reply
    has no distance and ``reason`` says why.

    Parameters
    ----------
    result : FrameResult
        The pair to measure.
    parameters : str
        ``u=…;v=…`` or ``roi=x0,y0,x1,y1`` (`parse_range_parameters`).
    dense_of : callable
        ``result -> dense disparity`` (`QueryMaps.dense`), called once the query is valid.
    rect : Rectification
        The rectified camera (focal length, principal point, baseline).
    geometry : RigGeometry or None
        The floor model; None: no ground distance.
    max_disparity : int, optional
        The matcher's search range, px: the nearest measurable distance in a too-close reason.

    Returns
    -------
    dict
        `service.wire.messages.range_reply`: depth, 3-D range and ground distance of the
        rectangle (a pixel: its 5×5 neighbourhood), its disparity and confidence; ``reason``
        (None when there is a distance), ``too_close``, ``measured_u``/``measured_v``.
    """
    kind, roi, u, v = parse_range_parameters(parameters, result.disparity.shape)
    dense = dense_of(result)
    measured = result.measured()
    # the hot-path grid is the query map's too: the two option sets differ only in `refine`,
    # which changes values near discontinuities, not which blocks matched
    m = _measure(dense, roi, rect, measured)
    at_u, at_v = u, v
    reason = None
    if not math.isfinite(m.depth_cm) and not m.too_close:
        if kind == "pixel":
            radius = search_px(result)
            near = _nearest_matched(dense, measured, u, v, radius)
            if near is None:
                reason = f"no matched block within {radius} px (too little texture there)"
            else:
                at_u, at_v = near
                height, width = dense.shape
                roi = (max(0, at_u - 2), max(0, at_v - 2), min(width, at_u + 3), min(height, at_v + 3))
                m = _measure(dense, roi, rect, measured)
                if not math.isfinite(m.depth_cm) and not m.too_close:
                    reason = f"the matched blocks within {radius} px disagree"
        else:
            reason = "no matched block in the rectangle (too little texture there)"
    if m.too_close:
        nearest = ""
        if max_disparity:
            nearest = f" ({rect.focal_px * rect.baseline_cm / max_disparity / 100.0:.2f} m, the search range)"
        reason = f"too close: nearer than the nearest distance this rig measures{nearest}"
    ground = math.nan
    if geometry is not None and math.isfinite(m.depth_cm):
        cam = np.array(
            [
                (at_u - rect.cx) * m.depth_cm / rect.focal_px,
                (at_v - rect.cy) * m.depth_cm / rect.focal_px,
                m.depth_cm,
            ]
        )
        p = geometry.camera_to_world(cam)
        ground = math.hypot(float(p[0]), float(p[1]))
    found = math.isfinite(m.depth_cm)
    return range_reply(
        frame=result.pair.frame,
        stamp_ns=result.pair.stamp_ns,
        query=parameters,
        u=u,
        v=v,
        distance={
            "depth_cm": m.depth_cm,
            "range_cm": m.range_cm,
            "ground_cm": ground,
            "disparity_px": m.disparity_px,
            "confidence": m.confidence,
        },
        reason=reason,
        too_close=m.too_close,
        measured_at=(at_u, at_v) if found else None,
    )


def search_px(result) -> int:
    """How far a pixel query looks for a matched block: one block step (the blocks' spacing), px."""
    return int(result.block_step) if getattr(result, "block_step", 0) else DEFAULT_SEARCH_PX


def _measure(dense: np.ndarray, roi, rect, measured):
    return measure_roi(
        dense, roi, focal_px=rect.focal_px, baseline_cm=rect.baseline_cm, cx=rect.cx, cy=rect.cy, measured_mask=measured
    )


def _nearest_matched(dense: np.ndarray, measured, u: float, v: float, radius: int) -> tuple[int, int] | None:
    """The matched pixel nearest to (u, v) within ``radius`` px (Euclidean), or None."""
    height, width = dense.shape
    ui, vi = int(round(u)), int(round(v))
    x0, x1 = max(0, ui - radius), min(width, ui + radius + 1)
    y0, y1 = max(0, vi - radius), min(height, vi + radius + 1)
    patch = dense[y0:y1, x0:x1]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(patch) & (patch > 0)
    if measured is not None:
        ok &= measured[y0:y1, x0:x1]
    ys, xs = np.nonzero(ok)
    if xs.size == 0:
        return None
    d2 = (xs + x0 - u) ** 2 + (ys + y0 - v) ** 2
    k = int(np.argmin(d2))
    if d2[k] > radius * radius:
        return None
    return int(xs[k] + x0), int(ys[k] + y0)
