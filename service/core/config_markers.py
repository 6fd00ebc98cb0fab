"""``[detect.markers]`` of the configuration (`service.core.config` builds and checks it)."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["MARKER_COUNTS", "MarkerProblem", "MarkerSizeConfig", "MarkersConfig"]

# markers per dictionary, by config name (cv2.aruco's predefined dictionaries, whose ids are in
# service.detect.markers.DICTIONARIES; the counts are checked against cv2 in the tests)
MARKER_COUNTS = {
    "apriltag_36h11": 587,
    "apriltag_36h10": 2320,
    "apriltag_25h9": 35,
    "apriltag_16h5": 30,
    "aruco_original": 1024,
    "aruco_mip_36h12": 250,
    **{f"{n}x{n}_{k}": k for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)},
}


@dataclass(frozen=True)
class MarkerSizeConfig:
    """One ``[[detect.markers.sizes]]`` entry: the printed side of marker ``id``."""

    id: int = field(metadata={"min": 0, "max": 65535})
    size_cm: float = field(metadata={"min": 0.5, "max": 1000.0})


@dataclass(frozen=True)
class MarkersConfig:
    """Fiducial markers (AprilTag / ArUco) as objects, ranged by stereo and by their printed size."""

    enabled: bool = False
    dictionary: str = field(default="apriltag_36h11", metadata={"choices": tuple(MARKER_COUNTS)})
    size_cm: float = field(default=0.0, metadata={"min": 0.0, "max": 1000.0})  # the black square's side (0: unknown)
    sizes: tuple[MarkerSizeConfig, ...] = ()  # per-id sides overriding size_cm
    scan_every: int = field(default=8, metadata={"min": 1, "max": 100})  # whole-view scans every N pairs

    def __post_init__(self) -> None:
        """Each per-id size of a marker of the dictionary, given once (else `MarkerProblem`)."""
        count = MARKER_COUNTS.get(self.dictionary)
        seen: dict[int, int] = {}
        for i, entry in enumerate(self.sizes):
            key = f"detect.markers.sizes.{i}.id"
            if count is not None and entry.id >= count:
                raise MarkerProblem(key, f"must be a marker of {self.dictionary} (0..{count - 1}), got {entry.id}")
            if entry.id in seen:
                raise MarkerProblem(
                    key, f"marker {entry.id} is given a size twice (also detect.markers.sizes.{seen[entry.id]})"
                )
            seen[entry.id] = i


class MarkerProblem(ValueError):
    """A ``[detect.markers]`` value that does not fit the others (`load_config` names key and file)."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message
