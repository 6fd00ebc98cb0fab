"""``[detect.markers]``: off by default, its dictionary, sizes and per-id sizes checked at load."""

from __future__ import annotations

import pytest

from service.core.config import load_config
from service.core.config_markers import MARKER_COUNTS
from service.core.errors import ConfigError
from service.daemon.assemble import processor_settings
from service.detect.markers import DICTIONARIES, dictionary_size


def test_off_by_default_and_nothing_handed_to_the_processor():
    config = load_config()
    assert config.detect.markers.enabled is False and config.detect.markers.dictionary == "apriltag_36h11"
    assert processor_settings(config, 64).markers is None


def test_enabled_with_per_id_sizes(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(
        '[detect.markers]\nenabled = true\ndictionary = "4x4_50"\nsize_cm = 15.0\n'
        "sizes = [{ id = 3, size_cm = 10.0 }, { id = 49, size_cm = 30.0 }]\n"
    )
    config = load_config(path)
    assert processor_settings(config, 64).markers == {
        "dictionary": "4x4_50",
        "size_cm": 15.0,
        "sizes_cm": {3: 10.0, 49: 30.0},
        "scan_every": 8,
    }


@pytest.mark.parametrize(
    "override, message",
    [
        (
            "detect.markers.sizes=[{id=587,size_cm=10}]",
            r"detect.markers.sizes.0.id: must be a marker of apriltag_36h11 \(0..586\), got 587",
        ),
        (
            "detect.markers.sizes=[{id=3,size_cm=10},{id=3,size_cm=5}]",
            "detect.markers.sizes.1.id: marker 3 is given a size twice",
        ),
        ("detect.markers.sizes=[{id=3}]", "detect.markers.sizes.0.size_cm: missing"),
        ("detect.markers.sizes=[{id=3,size_cm=0}]", r"detect.markers.sizes.0.size_cm: must be >= 0.5"),
        ("detect.markers.dictionary=qr", "detect.markers.dictionary: must be one of 'apriltag_36h11'"),
        ("detect.markers.size_cm=-1", "detect.markers.size_cm: must be >= 0.0"),
        ("detect.markers.scan_every=0", "detect.markers.scan_every: must be >= 1"),
        ("detect.markers.colour=1", "detect.markers.colour: unknown key"),
    ],
)
def test_bad_values_name_their_key(override, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_config(None, [override])
    assert "--set" in str(info.value)


def test_the_dictionaries_are_cv2s():
    assert set(MARKER_COUNTS) == set(DICTIONARIES)
    assert all(dictionary_size(name) == count for name, count in MARKER_COUNTS.items())
