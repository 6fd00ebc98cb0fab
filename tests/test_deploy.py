"""deploy/: the unit parses and is sandboxed, the config loads, the rules name stable devices,
install.sh is valid bash and installs into a temp root (dry run and for real, twice)."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from service.config import load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNIT = DEPLOY / "ranging.service"


def unit_entries(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd's INI dialect: repeated keys accumulate, comments start with # or ;."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"{path.name}: bad line {raw!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def test_unit_has_the_required_settings():
    unit = unit_entries(UNIT)
    service = unit["Service"]
    one = {k: v[-1] for k, v in service.items()}
    assert one["Type"] == "notify"
    assert one["Restart"] == "on-failure"
    assert 1 <= int(one["WatchdogSec"]) <= 30
    assert one["User"] == "ranging" and one["User"] != "root"
    assert set(one["SupplementaryGroups"].split()) == {"video", "dialout"}
    assert one["DevicePolicy"] == "closed" and one["PrivateDevices"] == "no"
    allowed = [v.split()[0] for v in service["DeviceAllow"]]
    assert "char-video4linux" in allowed and "/dev/ranging/serial" in allowed
    assert all(a.startswith(("char-video4linux", "char-tty", "/dev/ranging/", "/dev/video", "/dev/v4l/")) for a in allowed)
    assert one["ProtectSystem"] == "strict" and one["ProtectHome"] == "yes" and one["NoNewPrivileges"] == "yes"
    assert "/var/lib/ranging/tables" in one["ReadWritePaths"]
    assert one["CapabilityBoundingSet"] == ""
    assert one["ExecStart"].split()[:2] == ["/opt/ranging/venv/bin/ranging", "serve"]
    assert "--config /etc/ranging/ranging.toml" in one["ExecStart"]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    # the standard library parser reads it too (no duplicate sections, well-formed)
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read_string(UNIT.read_text())
    assert parser.get("Service", "Type") == "notify"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_is_clean(tmp_path):
    # verify wants ExecStart to exist: point it at a real executable in the temp dir
    program = tmp_path / "ranging"
    program.write_text("#!/bin/sh\nexit 0\n")
    program.chmod(0o755)
    unit = tmp_path / "ranging.service"
    unit.write_text(UNIT.read_text().replace("/opt/ranging/venv/bin/ranging", str(program)))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 even for unknown keys; its warnings on stderr are what matters
    relevant = [line for line in result.stderr.splitlines() if "ranging.service" in line]
    assert result.returncode == 0 and relevant == [], result.stderr
    # and it does catch mistakes (so a clean run means something)
    bad = tmp_path / "bad.service"
    bad.write_text(unit.read_text().replace("DevicePolicy=closed", "DevicePolcy=closed"))
    result = subprocess.run(["systemd-analyze", "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert "Unknown key" in result.stderr and "DevicePolcy" in result.stderr


def test_default_config_loads_and_matches_the_builtin_defaults():
    assert load_config(DEPLOY / "ranging.toml") == load_config()


def test_udev_rules_give_stable_names():
    rules = [line for line in (DEPLOY / "99-ranging-cameras.rules").read_text().splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
    symlinks = set()
    for rule in rules:
        pairs = [p.strip() for p in rule.split(",")]
        for pair in pairs:
            assert re.fullmatch(r'[A-Z_]+(\{[A-Za-z_]+\})?(==|!=|\+=|=|:=)"[^"]*"', pair), f"bad udev token {pair!r}"
        symlinks.update(re.findall(r'SYMLINK\+="([^"]+)"', rule))
        if 'SUBSYSTEM=="video4linux"' in rule:
            assert 'ATTR{index}=="0"' in rule and "ENV{ID_PATH}==" in rule  # by USB port, frames node
    assert {"ranging/left", "ranging/right", "ranging/serial"} <= symlinks
    # the default config uses those names
    cameras = load_config().cameras
    assert (cameras.left, cameras.right) == ("v4l2:/dev/ranging/left", "v4l2:/dev/ranging/right")


def test_install_script_is_valid_bash():
    result = subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert os.stat(DEPLOY / "install.sh").st_mode & stat.S_IXUSR


def run_install(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(DEPLOY / "install.sh"), *args], capture_output=True, text=True, timeout=60)


EXPECTED = [
    "etc/ranging/ranging.toml",
    "etc/ranging/zenoh/router.json5",
    "etc/ranging/zenoh/service-client.json5",
    "etc/systemd/system/ranging.service",
    "etc/udev/rules.d/99-ranging-cameras.rules",
    "opt/ranging/share/README.md",
]


def test_install_dry_run_changes_nothing(tmp_path):
    result = run_install("--dry-run", "--root", str(tmp_path), "--no-venv")
    assert result.returncode == 0, result.stderr
    assert list(tmp_path.iterdir()) == []
    for path in EXPECTED:
        assert str(tmp_path / path) in result.stdout
    assert "(dry run)" in result.stdout


def test_install_into_a_temp_root_is_idempotent(tmp_path):
    first = run_install("--root", str(tmp_path), "--no-venv")
    assert first.returncode == 0, first.stderr
    for path in EXPECTED:
        assert (tmp_path / path).is_file(), path
    assert (tmp_path / "var/lib/ranging/tables").is_dir()
    assert (tmp_path / "etc/systemd/system/ranging.service").read_text() == UNIT.read_text()
    assert load_config(tmp_path / "etc/ranging/ranging.toml") == load_config()
    assert oct((tmp_path / "etc/ranging/ranging.toml").stat().st_mode & 0o777) == "0o640"
    # again: nothing to do
    second = run_install("--root", str(tmp_path), "--no-venv")
    assert second.returncode == 0, second.stderr
    assert [line for line in second.stdout.splitlines() if line.startswith("+ ")] == []
    # an edited config is kept; the new default lands next to it
    config = tmp_path / "etc/ranging/ranging.toml"
    config.write_text(config.read_text().replace('robot_id = "robot1"', 'robot_id = "rover7"'))
    third = run_install("--root", str(tmp_path), "--no-venv")
    assert third.returncode == 0, third.stderr
    assert load_config(config).robot_id == "rover7"
    assert load_config(config.with_name("ranging.toml.dist")).robot_id == "robot1"


def test_install_rejects_unknown_options(tmp_path):
    result = run_install("--frobnicate")
    assert result.returncode == 2 and "unknown option --frobnicate" in result.stderr
