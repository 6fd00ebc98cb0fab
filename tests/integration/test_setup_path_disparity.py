"""Issue 13 item 7: `ranging disparity --out x.png` scaled to the map's own range (or --range),
with a colour bar; real `python -m service disparity` runs on the vendored Tsukuba pair."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.cli.stereo import map_range, parse_range, preview_png
from tests.support import faultkit as fk

TSUKUBA = fk.ROOT / "tests" / "data" / "middlebury" / "tsukuba"
PAIR = [str(TSUKUBA / "left.png"), str(TSUKUBA / "right.png")]


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _turbo(values) -> np.ndarray:
    return cv2.applyColorMap(np.asarray(values, np.uint8).reshape(1, -1), cv2.COLORMAP_TURBO)[0]


@pytest.mark.system
def test_a_small_disparity_range_spans_the_whole_colour_map(tmp_path):
    """Tsukuba (<= 15 px) with --max-disparity 64: no longer uniformly blue."""
    out = tmp_path / "d.png"
    npy = tmp_path / "d.npy"
    proc = fk.run_cli(["disparity", *PAIR, "--max-disparity", "64", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    assert fk.run_cli(["disparity", *PAIR, "--max-disparity", "64", "--out", str(npy)]).returncode == 0
    disp = np.load(npy)
    valid = np.isfinite(disp)
    lo, hi = float(disp[valid].min()), float(disp[valid].max())
    assert hi < 20  # the scene's own range, far below 64
    assert f"colours {lo:.1f}-{hi:.1f} px" in proc.stdout or f"colours {lo:.0f}-" in proc.stdout
    image = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert image.shape == (288, 384, 3)  # the input's size: the legend sits in a corner
    body = image[:240]  # above the legend
    # the nearest and the farthest valid pixels get the two ends of the turbo map
    near = np.unravel_index(np.nanargmax(np.where(valid[:240], disp[:240], -np.inf)), disp[:240].shape)
    assert np.abs(body[near].astype(int) - _turbo([255])[0].astype(int)).max() <= 12
    # many hues, not one blue: the preview uses the whole map
    hues = cv2.cvtColor(body, cv2.COLOR_BGR2HSV)[..., 0][valid[:240]]
    assert np.percentile(hues, 95) - np.percentile(hues, 5) > 60


def test_the_colour_bar_shows_the_map_low_to_high(tmp_path):
    disp = np.tile(np.linspace(2.0, 12.0, 320, dtype=np.float32), (240, 1))
    image = _decode(preview_png(disp))
    corner = image[-20:, :200]
    # the bar: a run of pixels going from turbo's low end (dark blue) to its high end (dark red)
    row = next(
        r
        for r in range(corner.shape[0])
        if (np.abs(corner[r].astype(int) - _turbo([0])[0]).max(axis=1) < 25).any()
        and (np.abs(corner[r].astype(int) - _turbo([255])[0]).max(axis=1) < 25).any()
    )
    line = corner[row].astype(int)
    first_low = np.argmax(np.abs(line - _turbo([0])[0]).max(axis=1) < 25)
    last_high = len(line) - 1 - np.argmax((np.abs(line - _turbo([255])[0]).max(axis=1) < 25)[::-1])
    assert last_high - first_low >= 16
    # and the map above it is scaled 2..12: the left edge low, the right edge high
    assert np.abs(image[100, 0].astype(int) - _turbo([0])[0]).max() <= 12
    assert np.abs(image[100, -1].astype(int) - _turbo([255])[0]).max() <= 12
    # labels: white text in the corner box
    assert (corner.min(axis=2) > 200).sum() > 20


@pytest.mark.system
def test_range_option_fixes_the_scale_and_clips(tmp_path):
    disp = np.tile(np.linspace(0.0, 30.0, 300, dtype=np.float32), (100, 1))
    image = _decode(preview_png(disp, (10.0, 20.0)))
    assert np.abs(image[10, 0].astype(int) - _turbo([0])[0]).max() <= 12  # 0 clipped to LO
    assert np.abs(image[10, -1].astype(int) - _turbo([255])[0]).max() <= 12  # 30 clipped to HI
    mid = int(round(15.0 / 30.0 * 299))
    assert np.abs(image[10, mid].astype(int) - _turbo([128])[0]).max() <= 20
    out = tmp_path / "r.png"
    proc = fk.run_cli(["disparity", *PAIR, "--max-disparity", "16", "--range", "0,16", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    assert "colours 0-16 px" in proc.stdout


def test_no_valid_disparity_is_black_with_a_note():
    image = _decode(preview_png(np.full((60, 200), np.nan, np.float32)))
    assert image[:30].max() == 0
    assert image[-15:].max() > 200  # the note "no valid disparity"
    assert map_range(np.full((4, 4), np.nan, np.float32)) is None
    assert map_range(np.full((4, 4), 5.0, np.float32)) == (5.0, 6.0)


@pytest.mark.system
@pytest.mark.parametrize(
    "value, says",
    [
        ("5,3", "--range '5,3': LO must be below HI (both finite px), e.g. --range 0,16"),
        ("a,b", "--range 'a,b': expected LO,HI in px, e.g. --range 0,16"),
        ("1,2,3", "--range '1,2,3': expected LO,HI in px"),
        ("0,inf", "--range '0,inf': LO must be below HI (both finite px)"),
    ],
)
def test_bad_range_is_one_line_exit_2(tmp_path, value, says):
    line = fk.one_clear_error(fk.run_cli(["disparity", *PAIR, "--range", value, "--out", str(tmp_path / "x.png")]))
    assert line.startswith(f"ranging: error: {says}")
    with pytest.raises(ValueError):
        parse_range(value)


@pytest.mark.system
def test_range_with_a_value_format_is_refused(tmp_path):
    line = fk.one_clear_error(fk.run_cli(["disparity", *PAIR, "--range", "0,16", "--out", str(tmp_path / "x.npy")]))
    assert "--range applies to a .png preview only" in line
