"""Ribbon files (TOML) and the printable ribbon (SVG at true scale, tiled for A4)."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from calibration_tables.ribbon import A4_MM, PACKAGE_DIR, load_ribbon, parse_ribbon, ribbon_svg_pages
from service.core.errors import ConfigError
from tests.conftest import ROOT

SVG = "{http://www.w3.org/2000/svg}"


def test_shipped_scale2_is_the_papers_adapted_scale():
    spec = load_ribbon(PACKAGE_DIR / "scale2.toml")
    widths = np.array(spec.stripes_cm)
    edges = spec.edges_cm
    assert spec.start_cm == 65.0 and spec.first in ("white", "black")
    # 5 cm stripes for the short range, 10 cm for the middle, 20 cm for the long range, in order.
    assert set(widths) == {5.0, 10.0, 20.0} and np.all(np.diff(widths) >= 0)
    assert np.all(widths[edges[:-1] < 190] == 5.0)
    assert np.all(widths[(edges[:-1] >= 200) & (edges[:-1] < 300)] == 10.0)
    assert np.all(widths[edges[:-1] >= 310] == 20.0)
    assert spec.end_cm > 410.0


def test_shipped_scale1_is_all_10cm_and_reaches_the_long_range():
    spec = load_ribbon("scale1")  # a bare shipped name works too
    assert set(spec.stripes_cm) == {10.0}
    assert spec.start_cm == 65.0 and spec.end_cm > 410.0


def test_round_trip_through_toml():
    spec = load_ribbon("scale2")
    assert parse_ribbon(spec.to_toml(), source="x") == spec


@pytest.mark.parametrize(
    "text, expected",
    [
        ('width_cm = 15\nfirst = "white"\nstripes_cm = [5]\n', "missing start_cm"),
        ('start_cm = 65\nwidth_cm = 15\nfirst = "white"\nstripes_cm = [5]\ncolour = 1\n', "unknown key(s) colour"),
        ('start_cm = 65\nwidth_cm = 15\nfirst = "grey"\nstripes_cm = [5]\n', 'first must be "white" or "black"'),
        ('start_cm = 65\nwidth_cm = 15\nfirst = "white"\nstripes_cm = [5, -1]\n', "stripes_cm[1] must be a number > 0"),
        ('start_cm = 65\nwidth_cm = 0\nfirst = "white"\nstripes_cm = [5]\n', "width_cm must be a number > 0"),
        ('start_cm = "far"\nwidth_cm = 15\nfirst = "white"\nstripes_cm = [5]\n', "start_cm must be a number > 0"),
        ('start_cm = 65\nwidth_cm = 15\nfirst = "white"\nstripes_cm = []\n', "stripes_cm must be a non-empty list"),
        ("start_cm = = 65\n", "not valid TOML"),
    ],
)
def test_invalid_ribbon_files_are_refused_naming_the_file(tmp_path, text, expected):
    path = tmp_path / "bad_ribbon.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_ribbon(path)
    assert str(path) in str(info.value) and expected in str(info.value)


def test_missing_ribbon_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_ribbon(tmp_path / "nope.toml")


def _rects(svg: str):
    root = ET.fromstring(svg)
    return root, [
        r for r in root.iter(f"{SVG}rect") if r.get("fill") in ("#000000", "#ffffff") and r.get("height") != "2"
    ]


@pytest.mark.parametrize("name", ["scale1", "scale2"])
def test_svg_pages_print_the_ribbon_at_true_scale(name):
    spec = load_ribbon(name)
    pages = ribbon_svg_pages(spec, name=name)
    total_mm = 0.0
    black_white = []
    for svg in pages:
        root, rects = _rects(svg)
        # A4 at 1 user unit = 1 mm.
        assert root.get("width") == f"{A4_MM[0]:g}mm" and root.get("height") == f"{A4_MM[1]:g}mm"
        assert root.get("viewBox") == f"0 0 {A4_MM[0]:g} {A4_MM[1]:g}"
        stripes = [r for r in rects if float(r.get("width")) < A4_MM[0]]  # not the page background
        for r in stripes:
            x, y, w, h = (float(r.get(k)) for k in ("x", "y", "width", "height"))
            assert 0 <= x and x + w <= A4_MM[0] and 0 <= y and y + h <= A4_MM[1]  # on the page
            assert w == pytest.approx(spec.width_cm * 10.0)  # one column: the full width
            total_mm += h
        # Far end at the top: list stripes bottom (near) to top (far).
        black_white.extend(r.get("fill") for r in sorted(stripes, key=lambda r: -float(r.get("y"))))
        assert "100 mm" in svg and "cut" in svg or len(pages) == 1
    assert total_mm == pytest.approx(spec.length_cm * 10.0)
    # The stripes' colours alternate from `first` (pieces of one stripe split over two pages repeat).
    merged = [c for i, c in enumerate(black_white) if i == 0 or c != black_white[i - 1]]
    assert len(merged) == len(spec.stripes_cm)
    assert merged[0] == ("#ffffff" if spec.first == "white" else "#000000")


def test_wide_ribbon_is_split_across_pages():
    spec = parse_ribbon('start_cm = 50\nwidth_cm = 40\nfirst = "black"\nstripes_cm = [10, 10, 10]\n')
    pages = ribbon_svg_pages(spec)
    widths = {float(r.get("width")) for svg in pages for r in _rects(svg)[1] if float(r.get("width")) < A4_MM[0]}
    assert len(pages) >= 2 and max(widths) < 400.0
    assert any("join page" in svg for svg in pages)


def _run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "service", *args], cwd=cwd, capture_output=True, text=True, timeout=60)


@pytest.mark.system
def test_cli_writes_the_pages(tmp_path):
    result = _run("table", "ribbon", str(PACKAGE_DIR / "scale2.toml"), "--out", str(tmp_path / "pages"))
    assert result.returncode == 0, result.stderr
    pages = sorted((tmp_path / "pages").glob("scale2_page_*.svg"))
    assert len(pages) == len(ribbon_svg_pages(load_ribbon("scale2")))
    ET.parse(pages[0])


@pytest.mark.system
def test_cli_bad_ribbon_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('start_cm = 65\nfirst = "white"\n')
    result = _run("table", "ribbon", str(bad), "--out", str(tmp_path / "pages"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in result.stderr
