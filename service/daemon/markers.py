"""The processor's marker stage (`[detect.markers]`): `service.detect.markers.MarkerDetector` on
the rectified grey pair, its markers published as objects; with markers off every call returns
at once, nothing is computed."""

from __future__ import annotations

from service.detect import markers as markers_mod

__all__ = ["MARKER_CLASS_ID", "UNSCANNED", "MarkerStage"]

MARKER_CLASS_ID = 254  # markers' class on the serial link (firmware_link/PROTOCOL.md: + their id and yaw)
UNSCANNED = ("obstacle", markers_mod.LABEL)  # objects not added to the sector scan (their own points are)


class MarkerStage:
    """Markers of one rig (``options``: `MarkerDetector.on`'s; None: off).

    ``class_ids``: the processor's label → serial class map, given the markers' class when on.
    """

    def __init__(self, options: dict | None, rect, max_disparity: int, class_ids: dict) -> None:
        self.detector = None if options is None else markers_mod.MarkerDetector.on(rect, max_disparity, **options)
        if self.detector is not None:
            class_ids[markers_mod.LABEL] = MARKER_CLASS_ID
            markers_mod.warm_kernels()  # before the daemon reports ready, not on the first marker

    @property
    def enabled(self) -> bool:
        return self.detector is not None

    def detect(self, left_grey, right_grey) -> list:
        """The markers of the rectified pair (`service.detect.markers.Marker`; none when off)."""
        return [] if self.detector is None else self.detector.detect(left_grey, right_grey)

    def estimates(self, marks, geometry, ids) -> list:
        """The markers' objects (``ids``: `service.daemon.obstacles.PublishedIds`; a marker's
        dictionary id is its track)."""
        return [markers_mod.marker_estimate(m, geometry, object_id=ids.get("m", m.marker_id)) for m in marks]

    def reset(self) -> None:
        """Forget the tracked markers (the next pair is scanned whole)."""
        if self.detector is not None:
            self.detector.reset()
