"""Why a colour class sees nothing: per-class counters of its blobs and what became of them (issue 11).

Per colour class, since the start: ``blobs`` found by the colour detector, ``implausible`` (a ball
whose image size does not fit its configured radius where it is: rejected), ``no_stereo`` (no
disparity from the rim match nor the map: not measured), ``published`` (objects sent). The status
carries them (``colours``); the first pair on which all of a class's blobs are rejected is logged
once per class, naming the configuration key to change.
"""

from __future__ import annotations

import logging
import math

log = logging.getLogger(__name__)

COUNTERS = ("blobs", "implausible", "no_stereo", "published")


def expected_radius_px(geometry, u: float, v: float, radius_cm: float) -> float | None:
    """Image radius (px) of a ball of ``radius_cm`` resting on the floor whose centre is seen at
    pixel (u, v); None when that ray does not meet the plane of its centre ahead."""
    centre = geometry.plane_point_at(float(u), float(v), float(radius_cm))
    if centre is None:
        return None
    dz = centre[2] - float(geometry.height_cm)  # from the camera's centre
    dist = math.sqrt(centre[0] * centre[0] + centre[1] * centre[1] + dz * dz)
    if dist <= radius_cm:
        return None
    return geometry.focal_px * radius_cm / math.sqrt(dist * dist - radius_cm * radius_cm)


def implied_radius_cm(geometry, u: float, v: float, measured_px: float) -> float | None:
    """The radius (cm) of a ball on the floor that would look ``measured_px`` in radius at (u, v)
    (the nearest of a geometric ladder of radii, 0.5–200 cm); None when none fits."""
    best, best_err = None, math.inf
    r = 0.5
    while r <= 200.0:
        expected = expected_radius_px(geometry, u, v, r)
        if expected is not None and expected > 0:
            err = abs(math.log(expected / max(measured_px, 1e-3)))
            if err < best_err:
                best, best_err = r, err
        r *= 1.05
    return best if best_err < math.log(1.2) else None


class ColourCounts:
    """The counters of each colour class (`COUNTERS`) and the once-per-class log line.

    Parameters
    ----------
    classes : sequence of ColourClass
        In configuration order (``detect.colours[i]`` is the class with ``class_id`` i + 1).
    """

    def __init__(self, classes) -> None:
        self.classes = {c.label: c for c in classes}
        self.counts = {c.label: dict.fromkeys(COUNTERS, 0) for c in classes}
        self.logged: set[str] = set()
        self._frame: dict[str, dict] = {}

    def reset(self) -> None:
        self.counts = {label: dict.fromkeys(COUNTERS, 0) for label in self.counts}
        self.logged = set()
        self._frame = {}

    def start(self) -> None:
        """A new pair."""
        self._frame = {}

    def add(self, label: str, what: str, hint=None) -> None:
        """One of ``label``'s blobs counts as ``what`` (a `COUNTERS` name); ``hint``: a callable giving
        the radius (cm) an implausible ball would have (called only for the log line)."""
        if label not in self.counts:
            return
        self.counts[label][what] += 1
        frame = self._frame.setdefault(label, dict.fromkeys(COUNTERS, 0) | {"hints": []})
        frame[what] += 1
        if hint is not None:
            frame["hints"].append(hint)

    def finish(self) -> None:
        """The pair is done: log a class whose blobs were all rejected, the first time it happens."""
        for label, frame in self._frame.items():
            if label in self.logged or not frame["blobs"] or frame["published"]:
                continue
            self.logged.add(label)
            log.warning("%s", self.explain(label, frame))

    def explain(self, label: str, frame: dict) -> str:
        """The log line of a class whose blobs were all rejected on one pair."""
        klass = self.classes[label]
        index = int(klass.class_id) - 1
        key = f"detect.colours[{index}]"
        head = f"colour class {label!r}: {frame['blobs']} blob(s) seen, none published"
        if frame["implausible"] >= frame["no_stereo"]:
            hints = sorted(h for h in (f() for f in frame["hints"][:5]) if h is not None)
            guess = hints[len(hints) // 2] if hints else None
            size = f" (they look like balls of about {guess:.0f} cm radius)" if guess else ""
            value = f"{guess:.0f}" if guess else "R"
            return (
                f"{head}: {frame['implausible']} rejected as implausible for a ball of radius "
                f"{float(klass.radius_cm or 0.0):g} cm{size}; set {key}.radius_cm to the ball's radius "
                f"(--set detect.colours.{index}.radius_cm={value})"
            )
        return (
            f"{head}: {frame['no_stereo']} without a stereo match (not in the right view, or nearer than "
            f"the search range); check stereo.min_range_m (nearer balls need a wider search) and the "
            f"calibration, or {key}'s colours for the right camera"
        )

    def status(self) -> dict:
        """The status message's ``colours``: per class label, its counters since the start."""
        return {label: dict(c) for label, c in self.counts.items()}
