"""deploy/: the unit parses and is sandboxed, the config loads, the rules name stable devices,
install.sh is valid bash and installs into a temp root (dry run and for real, twice), keeps every
file the user edited, updates the ones they did not, checks its prerequisites before changing
anything, puts `ranging` on PATH and prints the steps in order."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from service.core.config import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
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
    assert all(
        a.startswith(("char-video4linux", "char-tty", "/dev/ranging/", "/dev/video", "/dev/v4l/")) for a in allowed
    )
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
    rules = [
        line
        for line in (DEPLOY / "99-ranging-cameras.rules").read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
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


def run_install(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), *args], capture_output=True, text=True, timeout=60, env=env
    )


EXPECTED = [
    "etc/ranging/ranging.toml",
    "etc/ranging/zenoh/router.json5",
    "etc/ranging/zenoh/service-client.json5",
    "etc/systemd/system/ranging.service",
    "etc/udev/rules.d/99-ranging-cameras.rules",
    "opt/ranging/share/README.md",
]
# the files a user edits, with the file shipped for each
EDITABLE = {
    "etc/ranging/ranging.toml": DEPLOY / "ranging.toml",
    "etc/ranging/zenoh/router.json5": DEPLOY / "zenoh/router.json5",
    "etc/ranging/zenoh/service-client.json5": DEPLOY / "zenoh/service-client.json5",
    "etc/systemd/system/ranging.service": UNIT,
    "etc/udev/rules.d/99-ranging-cameras.rules": DEPLOY / "99-ranging-cameras.rules",
}


def tree(root: Path) -> dict[str, bytes | str]:
    """Every file (content) and link (target) under ``root``."""
    out: dict[str, bytes | str] = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = "-> " + os.readlink(path)
        elif path.is_file():
            out[rel] = path.read_bytes()
    return out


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


def test_install_twice_keeps_every_edited_file(tmp_path):
    """A clean root, install, edit every file a user edits, install again: each edited file is
    byte for byte the user's, each new default lands next to it as .dist, and a third run
    changes nothing."""
    root = tmp_path / "root"
    root.mkdir()
    first = run_install("--root", str(root), "--no-venv")
    assert first.returncode == 0, first.stderr
    edited = {}
    for rel in EDITABLE:
        path = root / rel
        # what a user does: the udev rules get their ports, the unit a changed setting, ...
        text = path.read_text()
        text = (
            text.replace("platform-xhci-hcd.0-usb-0:1.1:1.0", "pci-0000:00:14.0-usb-0:2:1.0")
            .replace("RestartSec=2", "RestartSec=7")
            .replace('robot_id = "robot1"', 'robot_id = "rover7"')
        )
        text += "\n# edited by the user\n" if not rel.endswith(".json5") else "\n// edited by the user\n"
        path.write_text(text)
        edited[rel] = path.read_bytes()
    second = run_install("--root", str(root), "--no-venv")
    assert second.returncode == 0, second.stderr
    for rel, content in edited.items():
        path = root / rel
        assert path.read_bytes() == content, f"{rel} was overwritten"
        assert path.with_name(path.name + ".dist").read_bytes() == EDITABLE[rel].read_bytes(), rel
        assert f"= {path} (kept: yours differs from the default" in second.stdout
        assert f"kept your {path}: compare with the new default: diff {path} {path}.dist" in second.stdout
    assert load_config(root / "etc/ranging/ranging.toml").robot_id == "rover7"
    # the third run: nothing to do, nothing changes
    before = tree(root)
    third = run_install("--root", str(root), "--no-venv")
    assert third.returncode == 0, third.stderr
    assert [line for line in third.stdout.splitlines() if line.startswith("+ ")] == []
    assert tree(root) == before


def test_install_updates_a_file_the_user_did_not_edit(tmp_path):
    """An older default, as an earlier install left it (its hash in the manifest), is updated;
    an edited one next to it is kept."""
    root = tmp_path / "root"
    root.mkdir()
    assert run_install("--root", str(root), "--no-venv").returncode == 0
    manifest = root / "opt/ranging/share/installed.sha256"
    rules = root / "etc/udev/rules.d/99-ranging-cameras.rules"
    unit = root / "etc/systemd/system/ranging.service"
    old_default = UNIT.read_text().replace("RestartSec=2", "RestartSec=1")  # what an older version shipped
    unit.write_text(old_default)
    import hashlib

    lines = manifest.read_text().splitlines()
    lines = [
        f"{hashlib.sha256(old_default.encode()).hexdigest()}  /etc/systemd/system/ranging.service"
        if line.endswith(" /etc/systemd/system/ranging.service")
        else line
        for line in lines
    ]
    manifest.write_text("\n".join(lines) + "\n")
    rules.write_text(rules.read_text() + "# mine\n")
    result = run_install("--root", str(root), "--no-venv")
    assert result.returncode == 0, result.stderr
    assert unit.read_text() == UNIT.read_text()  # updated: it was not edited
    assert f"~ {unit} (not edited since it was installed: updated to the new default)" in result.stdout
    assert not unit.with_name("ranging.service.dist").exists()
    assert rules.read_text().endswith("# mine\n")  # kept: edited
    # a file with no record at all (installed by hand, or by an older install.sh) counts as edited
    manifest.unlink()
    unit.write_text(old_default)
    result = run_install("--root", str(root), "--no-venv")
    assert unit.read_text() == old_default and unit.with_name("ranging.service.dist").read_text() == UNIT.read_text()


def test_install_puts_ranging_on_path_and_prints_the_steps_in_order(tmp_path):
    result = run_install("--root", str(tmp_path), "--no-venv")
    assert result.returncode == 0, result.stderr
    link = tmp_path / "usr/local/bin/ranging"
    assert link.is_symlink() and os.readlink(link) == "/opt/ranging/venv/bin/ranging"
    out = result.stdout
    steps = [
        out.index(f"  {n}. {word}")
        for n, word in enumerate(["cameras", "calibrate", "table", "configure", "enable"], 1)
    ]
    assert steps == sorted(steps), out
    assert "sudo systemctl stop ranging" in out[steps[1] : steps[2]]  # before a live calibration
    assert "--width 320 --height 240" in out and "--square 6.05" in out
    assert out.index("systemctl enable --now ranging") > steps[4]
    # a file of the user's at the link's place is kept
    link.unlink()
    link.write_text("#!/bin/sh\n")
    again = run_install("--root", str(tmp_path), "--no-venv")
    assert again.returncode == 0 and link.read_text() == "#!/bin/sh\n"
    assert f"= {link} (kept: it is not our link" in again.stdout


def test_install_checks_prerequisites_before_changing_anything(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    result = run_install("--root", str(root), "--python", str(tmp_path / "no-such-python"))
    assert result.returncode == 1
    assert "install.sh: prerequisite missing: " in result.stderr and "no-such-python not found" in result.stderr
    assert "nothing was changed" in result.stderr
    assert list(root.iterdir()) == []
    # a python without the venv module (Debian without python3-venv): the same, naming the package
    fake = tmp_path / "python3"
    fake.write_text('#!/bin/sh\ncase "$*" in *ensurepip*) exit 1;; esac\nexec %s "$@"\n' % shutil.which("python3"))
    fake.chmod(0o755)
    result = run_install("--root", str(root), "--python", str(fake))
    assert result.returncode == 1 and "sudo apt install python3-venv" in result.stderr, result.stderr
    assert list(root.iterdir()) == []
    # an old python
    old = tmp_path / "python-old"
    old.write_text(
        '#!/bin/sh\ncase "$*" in *version_info*">="*) exit 1;; *version_info*) echo 3.9; exit 0;; esac\nexit 0\n'
    )
    old.chmod(0o755)
    result = run_install("--root", str(root), "--python", str(old))
    assert result.returncode == 1 and "needs >= 3.11" in result.stderr, result.stderr
    assert list(root.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0 and shutil.which("setpriv") is None, reason="root without setpriv")
def test_install_on_this_machine_needs_root_and_says_so_before_anything(tmp_path):
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="ranging-install-"))  # one a non-root user can read
    folder.chmod(0o755)
    script = folder / "install.sh"
    shutil.copy(DEPLOY / "install.sh", script)
    script.chmod(0o755)
    cmd = ["bash", str(script), "--no-venv"]
    if os.geteuid() == 0:  # as nobody
        cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *cmd]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd="/")
    finally:
        shutil.rmtree(folder)
    assert result.returncode == 1
    assert "run it as root on this machine: sudo" in result.stderr and "nothing was changed" in result.stderr


def test_deploy_readme_states_the_architectures():
    text = (DEPLOY / "README.md").read_text()
    for arch in ("x86_64", "aarch64", "armv7l"):
        assert arch in text
    assert "tested" in text
