"""The adapted-scale floor table: build from ribbon images, dense per-pixel lookup, versioned file.

Model (`calibration_tables.floor_fit`): the stripe corners measured in the images fitted with the
floor→image homography of a pinhole camera (or a general one). The result is stored as a dense
per-pixel table, so the daemon's lookup is a bilinear read.

Validity. A pixel is *valid* when its floor point lies within the measured field: forward between
the nearest ribbon start and the farthest edge measured, laterally within the ribbons' lateral
span widened by ``lateral_margin_cm`` on each side. `FloorTable.lookup` returns ``None`` (and
`lookup_many` NaN) elsewhere: the table never extrapolates silently.

File format (``.npz``, no pickles): arrays ``forward_cm``, ``lateral_cm``, ``distance_cm``
(float32, H×W, NaN off the floor), ``valid`` (uint8 H×W), ``homography`` (3×3 float64,
floor (X, Y, 1) cm → image (u, v, 1) px), ``edges`` (raw per-edge rows, see `EDGE_COLUMNS`),
``corners`` (see `CORNER_COLUMNS`), ``sides`` (n_images×2×2) and ``header``: UTF-8 JSON as uint8
holding ``format`` (``"ranging-floor-table"``), ``version``, ``image_size`` [W, H], ``camera_id``,
``ribbon`` (the TOML's four keys), ``created`` (ISO 8601 UTC), ``images`` (name, offset_cm,
start_cm, edges used/skipped), ``fit`` (model, rms_px, corners), ``field`` and ``sha256`` (hex
digest over every other array's name, dtype, shape and bytes in name order).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import logging
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from calibration_tables.floor_fit import FloorFit, dense_floor, fit_floor, predicted_error
from calibration_tables.measure import ImageMeasurement, measure_ribbon
from calibration_tables.ribbon import PACKAGE_DIR, RibbonSpec, ribbon_from_dict
from service.core.errors import CalibrationError, ConfigError
from service.core.fileio import atomic_write_bytes

log = logging.getLogger(__name__)

FORMAT_NAME = "ranging-floor-table"
FORMAT_VERSION = 1
EDGE_COLUMNS = ("image", "k", "forward_cm", "line_a", "line_b", "v_centre_px", "width_px", "n_columns", "rms_px")
CORNER_COLUMNS = ("image", "lateral_cm", "forward_cm", "u_px", "v_px", "residual_px")
ARRAY_NAMES = ("forward_cm", "lateral_cm", "distance_cm", "valid", "homography", "edges", "corners", "sides")
DEFAULT_LATERAL_MARGIN_CM = 100.0
# Validity: predicted 1-sigma relative distance error at most this (extrapolation guard), and the
# corner noise assumed at least this (the fit's rms can be optimistic on clean images), px.
DEFAULT_MAX_REL_SIGMA = 0.004
SIGMA_FLOOR_PX = 0.1


@dataclass(frozen=True, eq=False)
class FloorTable:
    """A per-pixel floor table for one camera and image size.

    Attributes
    ----------
    image_size : (int, int)
        (width, height) px.
    forward_cm, lateral_cm, distance_cm : ndarray, float32, H×W
        Floor coordinates of each pixel centre (Y forward, X right of the robot's heading) and the
        ground distance ``hypot(X, Y)``, cm; NaN above the horizon.
    valid : ndarray, bool, H×W
        Pixels whose floor point lies within/near the measured field.
    homography : ndarray, (3, 3)
        Floor (X, Y, 1) cm → image (u, v, 1) px.
    ribbon : RibbonSpec
    camera_id : str
    header : dict
        The file header (created, images, fit, field, …).
    edges, corners, sides : ndarray
        Raw measurements (`EDGE_COLUMNS`, `CORNER_COLUMNS`, per-image side lines ``u = c + d·v``).
    """

    image_size: tuple[int, int]
    forward_cm: np.ndarray
    lateral_cm: np.ndarray
    distance_cm: np.ndarray
    valid: np.ndarray
    homography: np.ndarray
    ribbon: RibbonSpec
    camera_id: str = ""
    header: dict = field(default_factory=dict)
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, len(EDGE_COLUMNS))))
    corners: np.ndarray = field(default_factory=lambda: np.zeros((0, len(CORNER_COLUMNS))))
    sides: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def lookup_many(self, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Floor position of image points, bilinear between pixel centres.

        Parameters
        ----------
        u, v : array_like of float
            Column and row, px (sub-pixel; pixel centres at integers), any matching shape.

        Returns
        -------
        forward_cm, lateral_cm, distance_cm : ndarray of float64
            NaN for points outside the image or the valid field.
        """
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if u.shape != v.shape:
            raise ValueError(f"u and v must have the same shape, got {u.shape} and {v.shape}")
        shape = u.shape
        u, v = u.ravel(), v.ravel()
        w, h = self.image_size
        out_f = np.full(u.shape, np.nan)
        out_l = np.full(u.shape, np.nan)
        inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        if inside.any():
            ui, vi = u[inside], v[inside]
            u0 = np.minimum(np.floor(ui).astype(np.int64), w - 2) if w > 1 else np.zeros(len(ui), np.int64)
            v0 = np.minimum(np.floor(vi).astype(np.int64), h - 2) if h > 1 else np.zeros(len(vi), np.int64)
            fu, fv = ui - u0, vi - v0
            u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
            nearest_ok = self.valid[np.rint(vi).astype(np.int64), np.rint(ui).astype(np.int64)]

            def interp(a: np.ndarray) -> np.ndarray:
                a00, a01 = a[v0, u0].astype(np.float64), a[v0, u1].astype(np.float64)
                a10, a11 = a[v1, u0].astype(np.float64), a[v1, u1].astype(np.float64)
                return a00 * (1 - fu) * (1 - fv) + a01 * fu * (1 - fv) + a10 * (1 - fu) * fv + a11 * fu * fv

            forward, lateral = interp(self.forward_cm), interp(self.lateral_cm)
            ok = nearest_ok & np.isfinite(forward) & np.isfinite(lateral)
            out_f[np.flatnonzero(inside)[ok]] = forward[ok]
            out_l[np.flatnonzero(inside)[ok]] = lateral[ok]
        return out_f.reshape(shape), out_l.reshape(shape), np.hypot(out_f, out_l).reshape(shape)

    def lookup(self, u: float, v: float) -> tuple[float, float, float] | None:
        """``(forward_cm, lateral_cm, distance_cm)`` of one image point (sub-pixel), or None outside the field."""
        forward, lateral, distance = self.lookup_many(np.array([u], float), np.array([v], float))
        if not np.isfinite(distance[0]):
            return None
        return float(forward[0]), float(lateral[0]), float(distance[0])

    def check_image_size(self, image_size: tuple[int, int], *, source: str = "table") -> None:
        """`CalibrationError` naming ``source`` unless the table is for ``image_size`` (width, height)."""
        if tuple(int(x) for x in image_size) != tuple(self.image_size):
            raise CalibrationError(
                f"{source}: table is for {self.width}x{self.height} images, not {image_size[0]}x{image_size[1]}"
            )


# ---------------------------------------------------------------------------------------------
# Building
# ---------------------------------------------------------------------------------------------


def build_table(
    images: Sequence[np.ndarray],
    ribbon: RibbonSpec,
    *,
    offsets_cm: Sequence[float] | None = None,
    starts_cm: Sequence[float | None] | None = None,
    camera_id: str = "",
    sources: Sequence[str] | None = None,
    lateral_margin_cm: float = DEFAULT_LATERAL_MARGIN_CM,
    min_stripe_px: float = 1.8,
    max_rel_sigma: float = DEFAULT_MAX_REL_SIGMA,
    model_name: str = "auto",
    intrinsics: dict | None = None,
) -> FloorTable:
    """Build the floor table from one or more images of the ribbon taken by one fixed camera.

    Parameters
    ----------
    images : sequence of ndarray (H×W×3 BGR or H×W, uint8)
        Rectified views of the ribbon, all the same size, camera not moved between them.
    ribbon : RibbonSpec
        The ribbon laid.
    offsets_cm : sequence of float, optional
        Lateral position of the ribbon's centre line in each image, cm (+ right); default 0.
    starts_cm : sequence of float or None, optional
        Near-end forward distance per image, cm (None: ``ribbon.start_cm``).
    camera_id : str
        Recorded in the table.
    sources : sequence of str, optional
        Image names for messages and the header.
    lateral_margin_cm : float
        How far beside the ribbons' lateral span the table stays valid, cm.
    min_stripe_px : float
        Edges are used only where both neighbouring stripes are at least this tall, px.
    max_rel_sigma : float
        A pixel is valid only where the fit's predicted 1-sigma distance error (see
        `predicted_error`) is at most this fraction of the distance.
    model_name : {"auto", "pinhole", "homography"}
        Floor model: a pinhole camera above the foot point (square pixels, no skew; 7 parameters +
        its position), a general homography (8), or ``auto``: the pinhole unless it fits clearly worse.
    intrinsics : dict, optional
        ``{"f_px", "cx", "cy"}`` of the rectified camera (e.g. from the stereo calibration's P1): the
        pinhole model then fits only the camera's rotation and height, which pins down the lateral
        scale and the far field much better than one narrow ribbon can.

    Returns
    -------
    FloorTable

    Raises
    ------
    CalibrationError
        Near end not in view, too few edges, images of different sizes (naming the image).
    """
    images = list(images)
    if not images:
        raise ValueError("build_table needs at least one image")
    offsets, starts, names = _per_image(len(images), offsets_cm, starts_cm, sources)
    intrinsics = _checked_intrinsics(intrinsics)
    if model_name not in ("auto", "pinhole", "homography"):
        raise ValueError(f"model_name must be 'auto', 'pinhole' or 'homography', got {model_name!r}")
    if not (math.isfinite(lateral_margin_cm) and lateral_margin_cm >= 0):
        raise ValueError(f"lateral_margin_cm must be >= 0, got {lateral_margin_cm!r}")
    measurements, size = _measure_images(images, ribbon, offsets, starts, names, min_stripe_px=min_stripe_px)
    floor = np.concatenate([m.corners_floor for m in measurements])
    img = np.concatenate([m.corners_image for m in measurements])
    fit = fit_floor(floor, img, size, model_name=model_name, intrinsics=intrinsics)
    if fit.rms > 1.0:
        log.warning(
            "floor homography fits the stripe corners with %.2f px rms: are the images rectified, and "
            "did the camera stay put?",
            fit.rms,
        )
    forward, lateral = dense_floor(fit.H, size)
    extent = FieldExtent.of(measurements, ribbon, lateral_margin_cm=lateral_margin_cm)
    distance = np.hypot(forward, lateral).astype(np.float32)
    keep = fit.keep
    sigma = predicted_error(fit.h_of, fit.params, floor[keep], img[keep], size, sigma_px=max(fit.rms, SIGMA_FLOOR_PX))
    with np.errstate(invalid="ignore"):
        valid = extent.contains(forward, lateral) & (sigma / distance <= max_rel_sigma)
    edges = np.concatenate([np.column_stack([np.full(len(m.edges), i), m.edges]) for i, m in enumerate(measurements)])
    corner_img = np.concatenate([np.full(len(m.corners_floor), i) for i, m in enumerate(measurements)])
    corners = np.column_stack([corner_img, floor, img, np.where(keep, fit.residuals, -fit.residuals)])
    return FloorTable(
        image_size=size,
        forward_cm=forward,
        lateral_cm=lateral,
        distance_cm=distance,
        valid=valid,
        homography=fit.H,
        ribbon=ribbon,
        camera_id=str(camera_id),
        header=_build_header(
            ribbon, camera_id, size, measurements, fit, extent, max_rel_sigma=max_rel_sigma, valid=valid
        ),
        edges=edges,
        corners=corners,
        sides=np.stack([m.sides for m in measurements]),
    )


def _per_image(
    n: int,
    offsets_cm: Sequence[float] | None,
    starts_cm: Sequence[float | None] | None,
    sources: Sequence[str] | None,
) -> tuple[list[float], list[float | None], list[str]]:
    """Offsets, near-end starts and names, one per image (defaults filled in); `ValueError` on a count mismatch."""
    offsets = [0.0] * n if offsets_cm is None else [float(x) for x in offsets_cm]
    starts = [None] * n if starts_cm is None else list(starts_cm)
    names = [f"image {i + 1}" for i in range(n)] if sources is None else [str(s) for s in sources]
    if not (len(offsets) == len(starts) == len(names) == n):
        raise ValueError(f"offsets_cm, starts_cm and sources must have one entry per image ({n})")
    return offsets, starts, names


def _checked_intrinsics(intrinsics: dict | None) -> dict | None:
    """``{"f_px", "cx", "cy"}`` as floats; `ValueError` unless finite with f_px > 0."""
    if intrinsics is None:
        return None
    try:
        intrinsics = {k: float(intrinsics[k]) for k in ("f_px", "cx", "cy")}
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"intrinsics must hold numbers f_px, cx, cy, got {intrinsics!r}") from None
    if not all(math.isfinite(x) for x in intrinsics.values()) or intrinsics["f_px"] <= 0:
        raise ValueError(f"intrinsics must be finite with f_px > 0, got {intrinsics!r}")
    return intrinsics


def _measure_images(
    images: list,
    ribbon: RibbonSpec,
    offsets: list[float],
    starts: list[float | None],
    names: list[str],
    *,
    min_stripe_px: float,
) -> tuple[list[ImageMeasurement], tuple[int, int]]:
    """Each image's stripe edges, in order, and the images' common (width, height).

    An image of another size than the first raises `CalibrationError` naming it (when it is reached).
    """
    size = None
    measurements: list[ImageMeasurement] = []
    for image, offset, start, name in zip(images, offsets, starts, names):
        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
            raise ValueError(f"{name}: expected an image array")
        this = (int(image.shape[1]), int(image.shape[0]))
        if size is None:
            size = this
        elif this != size:
            raise CalibrationError(f"{name} is {this[0]}x{this[1]} but the first image is {size[0]}x{size[1]}")
        measurements.append(
            measure_ribbon(
                image, ribbon.laid(offset_cm=offset, start_cm=start), source=name, min_stripe_px=min_stripe_px
            )
        )
    return measurements, size


@dataclass(frozen=True)
class FieldExtent:
    """The measured field on the floor: where the table is valid (world frame, cm).

    Attributes
    ----------
    y_near, y_far : float
        Forward span: the nearest ribbon start to the far end of the farthest ribbon, cm.
    x_lo, x_hi : float
        Lateral span: the ribbons' span widened by the lateral margin on each side, cm.
    lateral_margin_cm : float
        That margin, cm.
    """

    y_near: float
    y_far: float
    x_lo: float
    x_hi: float
    lateral_margin_cm: float

    @classmethod
    def of(cls, measurements: list[ImageMeasurement], ribbon: RibbonSpec, *, lateral_margin_cm: float) -> "FieldExtent":
        """The field the ribbons of ``measurements`` cover."""
        return cls(
            y_near=min(m.ribbon.start_cm for m in measurements),
            y_far=max(m.ribbon.start_cm + ribbon.length_cm for m in measurements),
            x_lo=min(m.ribbon.offset_cm for m in measurements) - ribbon.width_cm / 2 - lateral_margin_cm,
            x_hi=max(m.ribbon.offset_cm for m in measurements) + ribbon.width_cm / 2 + lateral_margin_cm,
            lateral_margin_cm=lateral_margin_cm,
        )

    def contains(self, forward: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """Floor points (forward, lateral cm) inside the field (False for NaN)."""
        with np.errstate(invalid="ignore"):
            return (forward >= self.y_near) & (forward <= self.y_far) & (lateral >= self.x_lo) & (lateral <= self.x_hi)


def _build_header(
    ribbon: RibbonSpec,
    camera_id: str,
    size: tuple[int, int],
    measurements: list[ImageMeasurement],
    fit: FloorFit,
    extent: FieldExtent,
    *,
    max_rel_sigma: float,
    valid: np.ndarray,
) -> dict:
    """The table file's header of a fresh build (see the module docstring)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "image_size": list(size),
        "camera_id": str(camera_id),
        "ribbon": ribbon.to_dict(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "images": [
            {
                "name": m.source,
                "offset_cm": m.ribbon.offset_cm,
                "start_cm": m.ribbon.start_cm,
                "edges_used": int(len(m.edges)),
                "edges_skipped": [int(k) for k in m.skipped],
                "last_edge_cm": float(m.edges[:, 1].max()),
            }
            for m in measurements
        ],
        "fit": {
            "model": fit.model,
            "rms_px": round(fit.rms, 4),
            "rms_homography_px": round(fit.rms_general, 4),
            "camera": fit.camera,
            "corners": int(len(fit.keep)),
            "outliers": int((~fit.keep).sum()),
            "max_residual_px": round(float(fit.residuals[fit.keep].max()), 4),
        },
        "field": {
            "forward_cm": [extent.y_near, extent.y_far],
            "lateral_cm": [extent.x_lo, extent.x_hi],
            "lateral_margin_cm": extent.lateral_margin_cm,
            "max_rel_sigma": max_rel_sigma,
            "valid_pixels": int(valid.sum()),
        },
        "edge_columns": list(EDGE_COLUMNS),
        "corner_columns": list(CORNER_COLUMNS),
    }


# ---------------------------------------------------------------------------------------------
# File format
# ---------------------------------------------------------------------------------------------


def default_table_path(camera_id: str, image_size: tuple[int, int]) -> Path:
    """``calibration_tables/<camera_id or 'camera'>_<W>x<H>.npz`` in this package's folder."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in (camera_id or "camera"))
    return PACKAGE_DIR / f"{safe}_{image_size[0]}x{image_size[1]}.npz"


def _arrays(table: FloorTable) -> dict[str, np.ndarray]:
    return {
        "forward_cm": np.ascontiguousarray(table.forward_cm, dtype=np.float32),
        "lateral_cm": np.ascontiguousarray(table.lateral_cm, dtype=np.float32),
        "distance_cm": np.ascontiguousarray(table.distance_cm, dtype=np.float32),
        "valid": np.ascontiguousarray(table.valid, dtype=np.uint8),
        "homography": np.ascontiguousarray(table.homography, dtype=np.float64),
        "edges": np.ascontiguousarray(table.edges, dtype=np.float64),
        "corners": np.ascontiguousarray(table.corners, dtype=np.float64),
        "sides": np.ascontiguousarray(table.sides, dtype=np.float64),
    }


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def table_to_bytes(table: FloorTable) -> bytes:
    """The table in the ``.npz`` file format (header with checksum)."""
    arrays = _arrays(table)
    header = dict(table.header)
    header.update(
        {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "image_size": list(table.image_size),
            "camera_id": table.camera_id,
            "ribbon": table.ribbon.to_dict(),
            "sha256": _checksum(arrays),
        }
    )
    header.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8), **arrays
    )
    return buffer.getvalue()


def save_table(table: FloorTable, path: str | os.PathLike) -> Path:
    """Write the table atomically (the previous file stays intact if writing fails)."""
    return atomic_write_bytes(path, table_to_bytes(table))


def table_from_bytes(data: bytes, *, source: str = "table", image_size: tuple[int, int] | None = None) -> FloorTable:
    """Parse the ``.npz`` format; `CalibrationError` naming ``source`` when corrupt, truncated or mismatched."""
    contents = _npz_contents(data, source)
    header = _header_of(contents, source)
    missing = [name for name in ARRAY_NAMES if name not in contents]
    if missing:
        raise CalibrationError(f"{source}: table is missing {', '.join(missing)}")
    arrays = {name: contents[name] for name in ARRAY_NAMES}
    if _checksum(arrays) != header.get("sha256"):
        raise CalibrationError(f"{source}: table checksum mismatch (the file is corrupt or was edited)")
    try:
        size = (int(header["image_size"][0]), int(header["image_size"][1]))
        ribbon = ribbon_from_dict(header["ribbon"], source=f"in {source}")
    except (KeyError, TypeError, ValueError, IndexError, ConfigError) as exc:
        raise CalibrationError(f"{source}: bad table header ({exc})") from None
    for name in ("forward_cm", "lateral_cm", "distance_cm", "valid"):
        if arrays[name].shape != (size[1], size[0]):
            raise CalibrationError(f"{source}: {name} is {arrays[name].shape}, not {size[1]}x{size[0]} (H×W)")
    if arrays["homography"].shape != (3, 3):
        raise CalibrationError(f"{source}: homography is {arrays['homography'].shape}, not 3x3")
    table = FloorTable(
        image_size=size,
        forward_cm=arrays["forward_cm"],
        lateral_cm=arrays["lateral_cm"],
        distance_cm=arrays["distance_cm"],
        valid=arrays["valid"].astype(bool),
        homography=arrays["homography"],
        ribbon=ribbon,
        camera_id=str(header.get("camera_id", "")),
        header=header,
        edges=arrays["edges"],
        corners=arrays["corners"],
        sides=arrays["sides"],
    )
    if image_size is not None:
        table.check_image_size(image_size, source=source)
    return table


def _npz_contents(data: bytes, source: str) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz``; `CalibrationError` for another kind of file or a broken one."""
    if not data.startswith(b"PK"):  # every .npz is a zip; anything else is another kind of file
        head = data[:4096].lstrip(b"\xef\xbb\xbf").lstrip()
        if head.startswith(b"%YAML") or b"!!opencv-matrix" in head:
            raise CalibrationError(
                f"{source}: is a calibration file (YAML), not a floor table; tables are the .npz "
                "files `ranging table build` writes"
            )
        if not data:
            raise CalibrationError(f"{source}: empty file, not a floor table (the .npz `ranging table build` writes)")
        raise CalibrationError(f"{source}: not a floor table (the .npz `ranging table build` writes)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            contents = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, zipfile.LargeZipFile) as exc:
        raise CalibrationError(f"{source}: not a readable floor table (corrupt or truncated: {exc})") from None
    return contents


def _header_of(contents: dict[str, np.ndarray], source: str) -> dict:
    """The table's JSON header; `CalibrationError` unless it is a floor table of this format version."""
    if "header" not in contents:
        raise CalibrationError(f"{source}: not a floor table (no header)")
    try:
        header = json.loads(contents["header"].tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{source}: corrupt table header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise CalibrationError(
            f"{source}: not a floor table (format {header.get('format') if isinstance(header, dict) else None!r})"
        )
    if header.get("version") != FORMAT_VERSION:
        raise CalibrationError(
            f"{source}: table format version {header.get('version')!r} is not supported "
            f"(this build reads {FORMAT_VERSION})"
        )
    return header


def load_table(path: str | os.PathLike, *, image_size: tuple[int, int] | None = None) -> FloorTable:
    """Read a table file; `CalibrationError` naming the file when missing, corrupt or for another image size.

    Parameters
    ----------
    path : path-like
    image_size : (width, height), optional
        Refuse a table made for another image size.
    """
    file = Path(path)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(f"table {path}: no such file") from None
    except OSError as exc:
        raise CalibrationError(f"table {path}: cannot read ({exc.strerror or exc})") from None
    return table_from_bytes(data, source=f"table {path}", image_size=image_size)
