"""Ribbon descriptions (TOML) and the printable ribbon (SVG at true scale, tiled for A4).

A ribbon file holds exactly four keys::

    start_cm   = 65.0          # camera foot point -> near end of the ribbon, cm (the near end must be in view)
    width_cm   = 15.0          # ribbon width, cm
    first      = "white"       # colour of the nearest stripe: "white" or "black"
    stripes_cm = [5.0, 5.0, …] # stripe widths from near to far, cm

Stripes alternate in colour from ``first``. Stripe edge ``k`` (``k = 0`` the near end, ``k = N``
the far end) lies ``start_cm + sum(stripes_cm[:k])`` cm in front of the camera's foot point.

`RibbonSpec` is the one ribbon type of the table library: the file's ribbon, laid straight ahead,
and (`RibbonSpec.laid`) the same ribbon where it lay in one photo: its centre line ``offset_cm``
beside the heading, its near end at another ``start_cm``. The file holds the four keys only.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core.errors import ConfigError
from service.core.fileio import atomic_write_text

RIBBON_KEYS = ("start_cm", "width_cm", "first", "stripes_cm")
COLOURS = ("white", "black")
PACKAGE_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class RibbonSpec:
    """A striped ribbon laid on the floor along the robot's heading (+Y).

    Attributes
    ----------
    start_cm : float
        Forward distance from the camera's foot point to the ribbon's near end, cm.
    width_cm : float
        Ribbon width, cm.
    first : str
        Colour of the nearest stripe, ``"white"`` or ``"black"``.
    stripes_cm : tuple of float
        Stripe widths (along the ribbon) from near to far, cm.
    offset_cm : float
        Lateral position of the ribbon's centre line, cm (+ right of the heading); not in the file
        (a photo's ``IMAGE@OFFSET``), 0 for a ribbon read from one.
    """

    start_cm: float
    width_cm: float
    first: str
    stripes_cm: tuple[float, ...]
    offset_cm: float = 0.0

    def __post_init__(self) -> None:
        problems = _problems(self.start_cm, self.width_cm, self.first, self.stripes_cm)
        if not _is_number(self.offset_cm):
            problems.append(f"offset_cm must be a finite number (got {self.offset_cm!r})")
        if problems:
            raise ValueError("bad ribbon: " + "; ".join(problems))

    def laid(self, *, offset_cm: float = 0.0, start_cm: float | None = None) -> "RibbonSpec":
        """This ribbon where it lay in one photo: centre line ``offset_cm`` right of the heading, near
        end ``start_cm`` ahead (None: this ribbon's ``start_cm``)."""
        start = self.start_cm if start_cm is None else float(start_cm)
        return dataclasses.replace(self, offset_cm=float(offset_cm), start_cm=start)

    @property
    def x_left_cm(self) -> float:
        """Lateral position of the ribbon's left side (seen from the camera), cm."""
        return self.offset_cm - self.width_cm / 2.0

    @property
    def x_right_cm(self) -> float:
        """Lateral position of the ribbon's right side, cm."""
        return self.offset_cm + self.width_cm / 2.0

    @property
    def edges_cm(self) -> np.ndarray:
        """Forward distance of every stripe edge (near end first, far end last), cm, shape (N+1,)."""
        return self.start_cm + np.concatenate([[0.0], np.cumsum(self.stripes_cm)])

    @property
    def end_cm(self) -> float:
        """Forward distance of the ribbon's far end, cm."""
        return float(self.edges_cm[-1])

    @property
    def length_cm(self) -> float:
        """Ribbon length, cm."""
        return float(sum(self.stripes_cm))

    def colour(self, index: int) -> str:
        """Colour of stripe ``index`` (0 = nearest)."""
        return self.first if index % 2 == 0 else COLOURS[1 - COLOURS.index(self.first)]

    def to_dict(self) -> dict:
        """The four keys of the file format (JSON/TOML-serialisable; ``offset_cm`` is not one)."""
        return {
            "start_cm": self.start_cm,
            "width_cm": self.width_cm,
            "first": self.first,
            "stripes_cm": list(self.stripes_cm),
        }

    def to_toml(self) -> str:
        """The ribbon as TOML text in the file format."""
        stripes = ", ".join(_num(s) for s in self.stripes_cm)
        return (
            f"start_cm = {_num(self.start_cm)}\nwidth_cm = {_num(self.width_cm)}\n"
            f'first = "{self.first}"\nstripes_cm = [{stripes}]\n'
        )


def _num(x: float) -> str:
    return repr(float(x))


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _problems(start_cm, width_cm, first, stripes_cm) -> list[str]:
    problems = []
    if not _is_number(start_cm) or start_cm <= 0:
        problems.append(f"start_cm must be a number > 0 (got {start_cm!r})")
    if not _is_number(width_cm) or width_cm <= 0:
        problems.append(f"width_cm must be a number > 0 (got {width_cm!r})")
    if first not in COLOURS:
        problems.append(f'first must be "white" or "black" (got {first!r})')
    if not isinstance(stripes_cm, (list, tuple)) or not stripes_cm:
        problems.append(f"stripes_cm must be a non-empty list of widths (got {stripes_cm!r})")
    else:
        bad = [i for i, s in enumerate(stripes_cm) if not _is_number(s) or s <= 0]
        if bad:
            problems.append(f"stripes_cm[{bad[0]}] must be a number > 0 (got {stripes_cm[bad[0]]!r})")
    return problems


def ribbon_from_dict(data: dict, *, source: str = "ribbon") -> RibbonSpec:
    """Validate a parsed ribbon mapping; `ConfigError` naming ``source`` on any problem."""
    if not isinstance(data, dict):
        raise ConfigError(f"ribbon {source}: expected a table of {', '.join(RIBBON_KEYS)}")
    missing = [k for k in RIBBON_KEYS if k not in data]
    unknown = sorted(set(data) - set(RIBBON_KEYS))
    problems = []
    if missing:
        problems.append("missing " + ", ".join(missing))
    if unknown:
        problems.append("unknown key(s) " + ", ".join(unknown) + f" (allowed: {', '.join(RIBBON_KEYS)})")
    if not missing:
        problems += _problems(data["start_cm"], data["width_cm"], data["first"], data["stripes_cm"])
    if problems:
        raise ConfigError(f"ribbon {source}: " + "; ".join(problems))
    return RibbonSpec(
        start_cm=float(data["start_cm"]),
        width_cm=float(data["width_cm"]),
        first=str(data["first"]),
        stripes_cm=tuple(float(s) for s in data["stripes_cm"]),
    )


def parse_ribbon(text: str, *, source: str = "ribbon") -> RibbonSpec:
    """Parse ribbon TOML text; `ConfigError` naming ``source`` when it is malformed or invalid."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"ribbon {source}: not valid TOML ({exc})") from None
    return ribbon_from_dict(data, source=source)


def load_ribbon(path: str | os.PathLike) -> RibbonSpec:
    """Read a ribbon TOML file; `ConfigError` naming the file when missing, malformed or invalid.

    A bare name such as ``scale2`` or ``scale2.toml`` that is not a file finds the shipped ribbon
    in this package.
    """
    file = Path(path)
    if not file.is_file():
        shipped = PACKAGE_DIR / (file.name if file.suffix == ".toml" else f"{file.name}.toml")
        if file.parent == Path(".") and shipped.is_file():
            file = shipped
        else:
            raise ConfigError(f"ribbon {path}: no such file")
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"ribbon {path}: cannot read ({exc})") from None
    return parse_ribbon(text, source=str(path))


# ---------------------------------------------------------------------------------------------
# Printable ribbon
# ---------------------------------------------------------------------------------------------

A4_MM = (210.0, 297.0)


@dataclass(frozen=True)
class _Tile:
    number: int
    row: int  # along the ribbon (0 = near end)
    column: int  # across the ribbon (0 = left, seen from the camera)
    y0_cm: float  # ribbon forward span on this page, cm from the foot point
    y1_cm: float
    x0_cm: float  # ribbon width span on this page, cm from the ribbon's left side
    x1_cm: float


def _tiles(spec: RibbonSpec, *, usable_w_mm: float, usable_h_mm: float) -> list[_Tile]:
    ncol = max(1, math.ceil(spec.width_cm * 10.0 / usable_w_mm - 1e-9))
    nrow = max(1, math.ceil(spec.length_cm * 10.0 / usable_h_mm - 1e-9))
    col_w = spec.width_cm / ncol
    row_h = spec.length_cm / nrow
    tiles = []
    for r in range(nrow):
        for c in range(ncol):
            tiles.append(
                _Tile(
                    number=len(tiles) + 1,
                    row=r,
                    column=c,
                    y0_cm=spec.start_cm + r * row_h,
                    y1_cm=spec.start_cm + (r + 1) * row_h,
                    x0_cm=c * col_w,
                    x1_cm=(c + 1) * col_w,
                )
            )
    return tiles


def ribbon_svg_pages(
    spec: RibbonSpec, *, margin_mm: float = 12.0, label_mm: float = 26.0, name: str = "ribbon"
) -> list[str]:
    """SVG pages (A4 portrait, 1 user unit = 1 mm) that print the ribbon at true scale.

    Parameters
    ----------
    spec : RibbonSpec
        The ribbon.
    margin_mm : float
        Unprinted page margin on every side, mm.
    label_mm : float
        Room beside the ribbon for distance labels, mm (left side of the page).
    name : str
        Shown in each page's caption.

    Returns
    -------
    list of str
        One SVG document per page, near end first. Each page shows its piece of the ribbon with
        cut marks at its four corners, the forward distance (cm from the camera's foot point) of
        every edge beside it, join marks naming the neighbouring pages, and a 100 mm check bar.
    """
    page_w, page_h = A4_MM
    usable_w = page_w - 2 * margin_mm - label_mm
    usable_h = page_h - 2 * margin_mm - 22.0  # room for caption and check bar
    if usable_w < 20 or usable_h < 20:
        raise ValueError(f"margin_mm={margin_mm} and label_mm={label_mm} leave no room on an A4 page")
    tiles = _tiles(spec, usable_w_mm=usable_w, usable_h_mm=usable_h)
    ncol = max(t.column for t in tiles) + 1
    nrow = max(t.row for t in tiles) + 1
    pages = []
    for tile in tiles:
        # Page layout: the far end of the piece at the top, as the ribbon is seen from the camera.
        piece = _Piece(tile, x_left=margin_mm + label_mm, y_top=margin_mm + 12.0)
        body = _stripe_rects(piece, spec) + _cut_marks(piece)
        if tile.column == 0:  # distance labels only on the leftmost column
            body += _edge_labels(piece, spec.edges_cm)
        body += _join_marks(piece, ncol=ncol, nrow=nrow)
        body += _caption_and_bar(tile, spec, len(tiles), name=name, margin_mm=margin_mm, page_h=page_h)
        pages.append(
            '<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{page_w:g}mm" height="{page_h:g}mm" '
            f'viewBox="0 0 {page_w:g} {page_h:g}">\n'
            f'<rect x="0" y="0" width="{page_w:g}" height="{page_h:g}" fill="#ffffff"/>\n'
            + "\n".join(body)
            + "\n</svg>\n"
        )
    return pages


@dataclass(frozen=True)
class _Piece:
    """Where one tile's piece of the ribbon sits on its page (mm; page y grows downwards)."""

    tile: _Tile
    x_left: float  # page x of the piece's left edge
    y_top: float  # page y of the piece's far end

    @property
    def width(self) -> float:
        return (self.tile.x1_cm - self.tile.x0_cm) * 10.0

    @property
    def height(self) -> float:
        return (self.tile.y1_cm - self.tile.y0_cm) * 10.0

    def page_y(self, y_cm: float) -> float:
        """Page y of the ribbon's forward distance ``y_cm``."""
        return self.y_top + (self.tile.y1_cm - y_cm) * 10.0


def _stripe_rects(piece: _Piece, spec: RibbonSpec) -> list[str]:
    """The stripes clipped to the piece, and a thin grey outline (white stripes stay visible for cutting)."""
    tile, edges = piece.tile, spec.edges_cm
    out = []
    for i in range(len(spec.stripes_cm)):
        a, b = max(edges[i], tile.y0_cm), min(edges[i + 1], tile.y1_cm)
        if b <= a:
            continue
        fill = "#000000" if spec.colour(i) == "black" else "#ffffff"
        out.append(
            f'<rect x="{piece.x_left:.3f}" y="{piece.page_y(b):.3f}" width="{piece.width:.3f}" '
            f'height="{(b - a) * 10:.3f}" fill="{fill}" stroke="none"/>'
        )
    out.append(
        f'<rect x="{piece.x_left:.3f}" y="{piece.y_top:.3f}" width="{piece.width:.3f}" height="{piece.height:.3f}" '
        'fill="none" stroke="#b0b0b0" stroke-width="0.1"/>'
    )
    return out


def _cut_marks(piece: _Piece) -> list[str]:
    """Short lines outside each corner, continuing the piece's borders."""
    out = []
    for cx in (piece.x_left, piece.x_left + piece.width):
        for cy, direction in ((piece.y_top, -1), (piece.y_top + piece.height, 1)):
            out.append(_line(cx, cy + direction * 2, cx, cy + direction * 8))
            side = -1 if cx == piece.x_left else 1
            out.append(_line(cx + side * 2, cy, cx + side * 8, cy))
    return out


def _edge_labels(piece: _Piece, edges: np.ndarray) -> list[str]:
    """A tick and the forward distance at every stripe edge inside the piece."""
    tile, x_left = piece.tile, piece.x_left
    out = []
    for e in edges:
        if tile.y0_cm - 1e-9 <= e <= tile.y1_cm + 1e-9:
            y = piece.page_y(e)
            out.append(_line(x_left - 4, y, x_left - 1, y, width=0.2))
            out.append(_text(x_left - 5, y + 1.0, f"{e:g} cm", size=2.6, anchor="end"))
    return out


def _join_marks(piece: _Piece, *, ncol: int, nrow: int) -> list[str]:
    """Labels naming the neighbouring pages at the piece's cut sides."""
    tile, x_left, y_top = piece.tile, piece.x_left, piece.y_top
    joins = []
    if tile.row > 0:
        near = f"near cut: join to page {tile.number - ncol} at {tile.y0_cm:.1f} cm"
        joins.append((y_top + piece.height + 4.5, near))
    if tile.row < nrow - 1:
        joins.append((y_top - 3.0, f"far cut: join to page {tile.number + ncol} at {tile.y1_cm:.1f} cm"))
    out = [_text(x_left + piece.width / 2, y, label, size=2.8, anchor="middle") for y, label in joins]
    if ncol > 1:
        if tile.column > 0:
            out.append(_text(x_left + 1, y_top + piece.height / 2, f"◀ join page {tile.number - 1}", size=2.6))
        if tile.column < ncol - 1:
            out.append(
                _text(
                    x_left + piece.width - 1,
                    y_top + piece.height / 2,
                    f"join page {tile.number + 1} ▶",
                    size=2.6,
                    anchor="end",
                )
            )
    return out


def _caption_and_bar(
    tile: _Tile, spec: RibbonSpec, n_pages: int, *, name: str, margin_mm: float, page_h: float
) -> list[str]:
    """The page's caption and a check bar: print at 100 % (no "fit to page"); the bar must measure 100 mm."""
    caption = (
        f"{name}: page {tile.number}/{n_pages} — {tile.y0_cm:.1f}–{tile.y1_cm:.1f} cm from the "
        f"camera's foot point; width {spec.width_cm:g} cm; far end at the top"
    )
    bar_y = page_h - margin_mm - 4.0
    return [
        _text(margin_mm, margin_mm + 3.0, caption, size=3.0),
        f'<rect x="{margin_mm:.3f}" y="{bar_y:.3f}" width="100" height="2" fill="#000000"/>',
        _text(margin_mm + 102.0, bar_y + 2.0, "check: this bar is 100 mm long (print at 100 %)", size=2.6),
    ]


def _line(x0, y0, x1, y1, *, width: float = 0.25) -> str:
    return f'<line x1="{x0:.3f}" y1="{y0:.3f}" x2="{x1:.3f}" y2="{y1:.3f}" stroke="#000000" stroke-width="{width}"/>'


def _text(x, y, text, *, size: float, anchor: str = "start") -> str:
    text = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return (
        f'<text x="{x:.3f}" y="{y:.3f}" font-family="sans-serif" font-size="{size}" '
        f'text-anchor="{anchor}" fill="#000000">{text}</text>'
    )


def write_ribbon_svgs(spec: RibbonSpec, out_dir: str | os.PathLike, *, name: str = "ribbon") -> list[Path]:
    """Write the ribbon's pages as ``{name}_page_NN.svg`` in ``out_dir`` (atomically); returns the paths."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"ribbon output {out_dir}: exists and is not a folder")
    paths = []
    for i, svg in enumerate(ribbon_svg_pages(spec, name=name), start=1):
        paths.append(atomic_write_text(out / f"{name}_page_{i:02d}.svg", svg))
    return paths
