"""The floor and obstacle keys of the configuration (issue 11): [rig], detect.obstacles' height band."""

from __future__ import annotations

import pytest

from service.core.config import load_config
from service.core.errors import ConfigError
from service.daemon.assemble import check_floor_settings


def test_no_mount_is_known_by_default_and_the_band_is_5_cm_to_1_5_m():
    c = load_config()
    assert (c.rig.height_m, c.rig.pitch_deg, c.rig.roll_deg) == (0.0, 0.0, 0.0)
    assert (c.rig.moved_height_m, c.rig.moved_angle_deg) == (0.04, 1.5)
    assert (c.detect.obstacles.min_height_m, c.detect.obstacles.max_height_m) == (0.05, 1.5)


def test_a_known_mount_is_typed_in():
    c = load_config(None, ["rig.height_m=0.42", "rig.pitch_deg=18.5", "rig.roll_deg=-1"])
    assert (c.rig.height_m, c.rig.pitch_deg, c.rig.roll_deg) == (0.42, 18.5, -1.0)


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["rig.pitch_deg=20"], "rig.pitch_deg: a known mount needs rig.height_m"),
        (["rig.roll_deg=2"], "rig.roll_deg: a known mount needs rig.height_m"),
        (["rig.height_m=-0.1"], "rig.height_m: must be >= 0.0"),
        (["rig.height_m=0.3", "rig.pitch_deg=95"], "rig.pitch_deg: must be <= 89.0"),
        (["detect.obstacles.min_height_m=0.5", "detect.obstacles.max_height_m=0.4"], "min_height_m: must be below"),
        (["rig.mount=1"], "rig.mount: unknown key"),
    ],
)
def test_bad_floor_keys_are_refused_naming_the_key(overrides, key):
    """Refused at load (one key) or when the daemon assembles its parts (two keys together)."""
    with pytest.raises(ConfigError, match=key.replace(".", r"\.").replace("(", r"\(")):
        check_floor_settings(load_config(None, overrides))
