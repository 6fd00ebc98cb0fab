"""The C99 reference (firmware_link/c): built with gcc, checked against the vectors, against
frames and noise from the Python side (both decoders must agree, counter for counter), and
fuzzed for a few seconds under AddressSanitizer + UBSan."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_link import framing as fr

C_DIR = Path(__file__).resolve().parents[3] / "firmware_link" / "c"
VECTORS = C_DIR.parent / "test_vectors.json"

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None or shutil.which("make") is None,
    reason="needs gcc and make to build firmware_link/c",
)


def _make(build: Path, *targets: str, **variables: str) -> subprocess.CompletedProcess:
    args = ["make", "-s", "-C", str(C_DIR), f"BUILD={build}", "CC=gcc"]
    args += [f"{k}={v}" for k, v in variables.items()] + list(targets)
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    build = tmp_path_factory.mktemp("rl_build")
    result = _make(build, f"{build}/test_host", f"{build}/fuzz_standalone")
    assert result.returncode == 0, result.stdout + result.stderr
    return build


def test_library_is_freestanding(tmp_path):
    # -Wconversion -Werror, -ffreestanding, and no external symbol (no libc, no allocation)
    result = _make(tmp_path, "freestanding")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "no external symbols" in result.stdout


def test_vectors(build):
    result = subprocess.run([build / "test_host", "vectors", VECTORS], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stdout + result.stderr
    n = sum(1 for line in VECTORS.read_text().splitlines() if '"kind": ' in line)
    assert result.stdout.strip() == f"vectors: {n} checked, 0 failed"


def test_vectors_check_detects_a_wrong_expectation(build, tmp_path):
    wrong = tmp_path / "wrong.json"
    wrong.write_text(VECTORS.read_text().replace('"expect": "29b1"', '"expect": "29b2"'))
    result = subprocess.run([build / "test_host", "vectors", wrong], capture_output=True, text=True, timeout=30)
    assert result.returncode == 1 and "FAIL crc check_123456789" in result.stderr


def _python_stream(rng: random.Random, n_frames: int) -> bytes:
    """Frames of every service type from the Python encoder, with noise and broken frames."""
    out = bytearray()
    for seq in range(n_frames):
        kind = rng.random()
        t_ms = rng.randrange(1 << 32)
        if kind < 0.4:
            objects = [
                [
                    rng.randrange(65536),
                    rng.randrange(256),
                    rng.randrange(65536),
                    rng.randrange(-18000, 18001),
                    rng.randrange(101),
                ]
                for _ in range(rng.randrange(0, 25))
            ]
            for row in objects:  # a marker's row (class 254) carries its marker id and yaw too
                if row[1] == fr.MARKER_CLASS_ID:
                    row += [rng.randrange(65536), rng.randrange(-18000, 18001)]
            frame = fr.encode_frame(fr.TYPE_OBJECTS, seq, t_ms, fr.pack_objects(objects))
        elif kind < 0.6:
            distances = [rng.choice([0, rng.randrange(65536)]) for _ in range(rng.randrange(0, 70))]
            frame = fr.encode_frame(
                fr.TYPE_SECTORS,
                seq,
                t_ms,
                fr.pack_sectors(rng.randrange(-18000, 18001), rng.randrange(1, 36001), distances),
            )
        elif kind < 0.75:
            frame = fr.encode_frame(
                fr.TYPE_HEARTBEAT,
                seq,
                t_ms,
                fr.pack_heartbeat(rng.randrange(5), rng.randrange(65536), rng.randrange(65536)),
            )
        elif kind < 0.85:
            frame = fr.encode_frame(fr.TYPE_PONG, seq, t_ms, fr.pack_pong(rng.randrange(1 << 32)))
        elif kind < 0.93:
            frame = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))  # noise
        else:  # a good frame with a flipped bit, or truncated
            good = fr.encode_frame(fr.TYPE_HEARTBEAT, seq, t_ms, fr.pack_heartbeat(1, 300, 0))
            broken = bytearray(good)
            if rng.random() < 0.5:
                broken[rng.randrange(len(good) - 1)] ^= 1 << rng.randrange(8)
            else:
                broken = broken[: rng.randrange(1, len(good) - 1)] + b"\x00"
            frame = bytes(broken)
        out += frame
    return bytes(out)


def _run_stream(build: Path, data: bytes) -> tuple[list[str], dict[str, int]]:
    result = subprocess.run([build / "test_host", "stream", "-"], input=data, capture_output=True, timeout=60)
    assert result.returncode == 0, result.stderr.decode()
    lines = result.stdout.decode().splitlines()
    counters = dict(item.split("=") for item in lines[-1].split()[1:])
    return lines[:-1], {k: int(v) for k, v in counters.items()}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_c_decodes_python_frames_like_python(build, seed):
    stream = _python_stream(random.Random(seed), 600)
    decoder = fr.FrameDecoder()
    expected = [fr.describe(p) for p in decoder.feed(stream)]
    lines, counters = _run_stream(build, stream)
    assert lines == expected
    assert counters == decoder.counters
    assert counters["frames"] > 400 and decoder.bad_frames > 10  # both paths exercised


def test_c_and_python_agree_on_random_bytes(build):
    noise = random.Random(7).randbytes(300_000)
    decoder = fr.FrameDecoder()
    packets = decoder.feed(noise)
    lines, counters = _run_stream(build, noise)
    assert lines == [fr.describe(p) for p in packets]
    assert counters == decoder.counters
    assert sum(counters.values()) > 1000


def test_standalone_fuzz_under_sanitizers(build):
    result = subprocess.run([build / "fuzz_standalone", "2", "12345"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "no crash" in result.stdout
    assert int(result.stdout.split()[1]) > 1000  # it actually ran


@pytest.mark.skipif(shutil.which("clang") is None, reason="libFuzzer needs clang (apt-get install clang)")
def test_libfuzzer_short_run(tmp_path):
    result = _make(tmp_path, f"{tmp_path}/fuzz_libfuzzer")
    if result.returncode != 0 and "fuzzer" in (result.stdout + result.stderr):
        pytest.skip(f"clang has no libFuzzer here: {result.stderr.strip()[:200]}")
    assert result.returncode == 0, result.stdout + result.stderr
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    import json

    for v in json.loads(VECTORS.read_text())["vectors"]:  # seed corpus: every vector frame
        if v["kind"] in ("frame", "bad"):
            (corpus / v["name"]).write_bytes(bytes.fromhex(v["hex"]))
    run = subprocess.run(
        [tmp_path / "fuzz_libfuzzer", "-max_total_time=2", "-max_len=1024", "-print_final_stats=1", corpus],
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "stat::number_of_executed_units" in run.stderr
