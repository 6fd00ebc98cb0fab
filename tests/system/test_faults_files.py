"""File faults.

1. ``ranging serve`` given a corrupt, truncated, empty or missing calibration or table, or one
   made for another image size: exit 2 at start, one ``ranging: error:`` line naming the file, no
   traceback, nothing served. The cases run as real processes, a few at a time.
2. ``ranging calibrate stereo`` (real chessboard pairs) and ``ranging table build`` (a rendered
   ribbon) SIGKILLed midway: the previous file stays intact under the target name and no partial
   file appears there. To kill inside the write itself — a window of milliseconds a timer would
   rarely hit — the real CLI runs under a launcher that stops the process (SIGSTOP) at one point
   of the write path: half the bytes written, before the fsync, before the rename; the test checks
   the disk while it is stopped, then SIGKILLs it. Plain kills at spread times are tried as well.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import pytest

from calibration_tables.ribbon import ribbon_from_dict
from calibration_tables.table import build_table, load_table, save_table
from service.calib.calibration import ideal_calibration, load_calibration, save_calibration
from tests.conftest import shared_path
from tests.support import faultkit as fk

SIZE = (320, 240)


# -- 1. bad files at start ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    rig = fk.sim_rig()
    fk.write_sim_recording(d / "rec", 2)
    save_calibration(rig.calibration(), d / "good.yaml")
    table = build_table([rig.ribbon_image()], ribbon_from_dict(rig.ribbon_spec(), source="sim ribbon"), camera_id="sim")
    save_table(table, d / "good.npz")
    big = fk.sim_rig(3, 0, 160, 120)
    save_table(
        build_table([big.ribbon_image()], ribbon_from_dict(big.ribbon_spec(), source="sim ribbon"), camera_id="big"),
        d / "other_size.npz",
    )
    save_calibration(ideal_calibration(f_px=150.0, baseline_cm=8.0, width=160, height=120), d / "other_size.yaml")
    cal, tab = (d / "good.yaml").read_bytes(), (d / "good.npz").read_bytes()
    rng = __import__("random").Random(11)
    (d / "garbage.yaml").write_bytes(rng.randbytes(4000))
    (d / "garbage_text.yaml").write_text("image_size: [320, 240\nM1: {{{\n")
    (d / "truncated.yaml").write_bytes(cal[: len(cal) // 2])
    (d / "empty.yaml").write_bytes(b"")
    (d / "garbage.npz").write_bytes(rng.randbytes(20000))
    (d / "truncated.npz").write_bytes(tab[: int(len(tab) * 0.6)])
    flipped = bytearray(tab)
    flipped[len(tab) // 2] ^= 0xFF
    (d / "flipped.npz").write_bytes(bytes(flipped))
    (d / "empty.npz").write_bytes(b"")
    (d / "a_directory.npz").mkdir()
    return d


CASES = {
    # name: (calibration, table) file names in the fixture's folder
    "calibration-garbage-bytes": ("garbage.yaml", "good.npz"),
    "calibration-garbage-text": ("garbage_text.yaml", "good.npz"),
    "calibration-truncated": ("truncated.yaml", "good.npz"),
    "calibration-empty": ("empty.yaml", "good.npz"),
    "calibration-missing": ("missing.yaml", "good.npz"),
    "calibration-other-image-size": ("other_size.yaml", "good.npz"),
    "table-garbage-bytes": ("good.yaml", "garbage.npz"),
    "table-truncated": ("good.yaml", "truncated.npz"),
    "table-one-byte-flipped": ("good.yaml", "flipped.npz"),
    "table-empty": ("good.yaml", "empty.npz"),
    "table-a-directory": ("good.yaml", "a_directory.npz"),
    "table-other-image-size": ("good.yaml", "other_size.npz"),
}


# These also run as real processes (the rest in-process through service.cli.main.main, the same code
# path from argv to exit code, to keep the suite fast).
PROCESS_CASES = (
    "calibration-garbage-bytes",
    "calibration-other-image-size",
    "table-truncated",
    "table-other-image-size",
)


def _config(files, name):
    cal, tab = CASES[name]
    settings = fk.file_settings(
        f"files{sorted(CASES).index(name)}", fk.free_port(), files / "rec", files / cal, **{"table": str(files / tab)}
    )
    return fk.write_config(files / f"{name}.toml", settings)


@pytest.fixture(scope="module")
def process_results(files):
    """The PROCESS_CASES as real ``serve`` processes, two at a time: {name: CompletedProcess}."""

    def run(name):
        return name, fk.run_cli(["serve", "--config", str(_config(files, name))], timeout_s=60.0)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(run, PROCESS_CASES))


def test_good_files_are_accepted(files):
    """Control: the fixture's good calibration and table load and fit the image size."""
    assert load_calibration(files / "good.yaml").image_size == SIZE
    assert load_table(files / "good.npz", image_size=SIZE) is not None


def _check_bad_start(files, name, result):
    cal, tab = CASES[name]
    bad = cal if name.startswith("calibration") else tab
    line = fk.one_clear_error(result, names=[files / bad])
    assert "ranging: serving" not in result.stdout
    if "other-image-size" in name:
        assert "160x120" in line and "320x240" in line, line
    return line


@pytest.mark.parametrize("name", list(CASES))
def test_bad_file_at_start_exits_2_naming_it(files, name, capsys):
    from service.cli.main import main

    code = main(["serve", "--config", str(_config(files, name))])
    out, err = capsys.readouterr()
    line = _check_bad_start(files, name, subprocess.CompletedProcess([], code, out, err))
    print(f"{name}: {line[:150]}")


@pytest.mark.system
@pytest.mark.parametrize("name", PROCESS_CASES)
def test_bad_file_at_start_exits_2_naming_it_process(files, process_results, name):
    _check_bad_start(files, name, process_results[name])


# -- 2. killed midway -----------------------------------------------------------------------------

# The real CLI, paused (SIGSTOP to itself) at one point of service.core.fileio's write path.
LAUNCHER = r"""
import os, signal, sys
point = os.environ["FK_PAUSE"]
def pause():
    os.kill(os.getpid(), signal.SIGSTOP)
if point == "write":
    real_fdopen = os.fdopen
    class HalfThenPause:
        def __init__(self, handle): self._h = handle
        def write(self, data):
            half = len(data) // 2
            self._h.write(data[:half]); self._h.flush(); pause()
            return half + self._h.write(data[half:])
        def __getattr__(self, name): return getattr(self._h, name)
        def __enter__(self): self._h.__enter__(); return self
        def __exit__(self, *a): return self._h.__exit__(*a)
    def fdopen(fd, mode="r", *a, **k):
        handle = real_fdopen(fd, mode, *a, **k)
        return HalfThenPause(handle) if "w" in mode else handle
    os.fdopen = fdopen
elif point == "fsync":
    real_fsync = os.fsync
    def fsync(fd):
        pause(); return real_fsync(fd)
    os.fsync = fsync
elif point == "replace":
    real_replace = os.replace
    def replace(src, dst, *a, **k):
        pause(); return real_replace(src, dst, *a, **k)
    os.replace = replace
from service.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def _stopped(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] == "T"
    except FileNotFoundError:
        return False


def _visible(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir() if not p.name.startswith(".")}


@pytest.fixture(scope="module")
def jobs(tmp_path_factory, files):
    """The two builds with their inputs, and a previous file of each kind."""
    d = tmp_path_factory.mktemp("kill")
    pairs = d / "pairs"
    pairs.mkdir()
    source = shared_path("calibration", "rig1", "pairs")
    for i in range(8):  # 1280×720 real chessboard pairs (7×6 inner corners, 60.5 mm squares)
        for side in "LR":
            shutil.copy(source / f"{i}_{side}.png", pairs / f"{i}_{side}.png")
    rig = fk.sim_rig()
    cv2.imwrite(str(d / "ribbon.png"), rig.ribbon_image())
    fk.write_config(d / "ribbon.toml", rig.ribbon_spec())
    return {
        "calibration": dict(
            args=["calibrate", "stereo", "--pairs", str(pairs), "--board", "7x6", "--square", "6.05"],
            previous=files / "good.yaml",
            name="calibration.yaml",
            load=lambda p: load_calibration(p),
        ),
        "table": dict(
            args=["table", "build", str(d / "ribbon.png"), "--ribbon", str(d / "ribbon.toml")],
            previous=files / "good.npz",
            name="table.npz",
            load=lambda p: load_table(p, image_size=SIZE),
        ),
    }


def _fresh_target(tmp_path: Path, job: dict) -> tuple[Path, bytes]:
    out = tmp_path / "out"
    out.mkdir()
    target = out / job["name"]
    previous = job["previous"].read_bytes()
    target.write_bytes(previous)
    return target, previous


def _check_intact(target: Path, previous: bytes, job: dict) -> None:
    assert target.read_bytes() == previous, "the previous file was changed"
    job["load"](target)  # and still loads
    assert _visible(target.parent) == {target.name}, sorted(target.parent.iterdir())


@pytest.mark.system
@pytest.mark.parametrize("point", ["write", "fsync", "replace"])
@pytest.mark.parametrize("kind", ["calibration", "table"])
def test_build_killed_inside_the_write_leaves_the_previous_file(tmp_path, jobs, kind, point):
    job = jobs[kind]
    target, previous = _fresh_target(tmp_path, job)
    env = dict(os.environ, PYTHONPATH=str(fk.ROOT), FK_PAUSE=point, XDG_CACHE_HOME=fk.cache_dir())
    proc = subprocess.Popen(
        [fk.PYTHON, "-c", LAUNCHER, *job["args"], "--out", str(target)],
        cwd=fk.ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        assert fk.wait_until(lambda: _stopped(proc.pid) or proc.poll() is not None, 60.0, step_s=0.01)
        assert proc.poll() is None, f"exited {proc.returncode} before the pause: {proc.stderr.read().decode()[-2000:]}"
        temps = [p for p in target.parent.iterdir() if p.name.startswith(f".{target.name}.")]
        assert len(temps) == 1, sorted(target.parent.iterdir())  # the write is under way, in a temp file
        assert target.read_bytes() == previous
        proc.send_signal(signal.SIGKILL)
        proc.wait(10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    _check_intact(target, previous, job)


@pytest.mark.system
@pytest.mark.slow
def test_calibration_killed_at_spread_times_leaves_a_whole_file(tmp_path, jobs):
    """Plain SIGKILLs at 50 %, 80 % and 95 % of the build's own duration (measured here):
    the target is either the previous file or the complete new one, never anything else."""
    kind = "calibration"
    job = jobs[kind]
    target, previous = _fresh_target(tmp_path, job)
    t0 = time.monotonic()
    done = fk.run_cli([*job["args"], "--out", str(target)], timeout_s=60.0)
    duration = time.monotonic() - t0
    assert done.returncode == 0, done.stderr
    new = target.read_bytes()
    assert new != previous
    outcomes = []
    for fraction in (0.5, 0.8, 0.95):
        target.write_bytes(previous)
        env = dict(os.environ, PYTHONPATH=str(fk.ROOT), XDG_CACHE_HOME=fk.cache_dir())
        proc = subprocess.Popen(
            [fk.PYTHON, "-m", "service", *job["args"], "--out", str(target)],
            cwd=fk.ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(fraction * duration)
        proc.kill()
        proc.wait()
        data = target.read_bytes()
        assert data in (previous, new), f"killed at {fraction:.0%}: the target is neither the old nor the new file"
        job["load"](target)
        assert _visible(target.parent) == {target.name}
        outcomes.append("old" if data == previous else "new")
    print(f"{kind}: build {duration:.1f} s; kills at 50/80/95 % left {outcomes}")


@pytest.mark.parametrize("kind", ["calibration", "table"])
def test_written_files_get_the_umask_permissions(tmp_path, kind):
    """A calibration or table saved atomically gets the umask's mode like any file (0644 under 022),
    not mkstemp's 0600: written by root or the installer, the service user can still read it."""
    old = os.umask(0o022)
    try:
        if kind == "calibration":
            path = fk.write_sim_calibration(tmp_path / "calibration.yaml")
        else:
            from calibration_tables.ribbon import ribbon_from_dict
            from calibration_tables.table import build_table, save_table

            rig_ = fk.sim_rig()
            path = save_table(
                build_table([rig_.ribbon_image()], ribbon_from_dict(rig_.ribbon_spec(), source="sim")),
                tmp_path / "table.npz",
            )
    finally:
        os.umask(old)
    mode = stat.S_IMODE(os.stat(path).st_mode)
    assert mode == 0o644, f"{path} written with mode {mode:o} (the service user cannot read it)"
