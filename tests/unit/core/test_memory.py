"""service.core.memory: heap trim and dropping idle library code from the resident set (real process memory)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

# A fresh interpreter: loads the matcher's kernels (numba → LLVM runs), drops LLVM's code pages,
# then checks the kernels still give the same disparities and that LLVM still compiles new code.
_CHILD = r"""
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from service.stereo import matcher as stereo
from service.core.memory import drop_library_text, release_free_memory

def rss_file_kb():
    return int(open('/proc/self/status').read().split('RssFile:')[1].split()[0])

rng = np.random.default_rng(1)
left = rng.integers(0, 256, (240, 320), dtype=np.uint8)
right = np.roll(left, -5, axis=1)
before = stereo.disparity(left, right, method="cbma")
rss0 = rss_file_kb()
freed_mb = drop_library_text("libllvmlite")
rss1 = rss_file_kb()
after = stereo.disparity(left, right, method="cbma")
assert np.array_equal(np.nan_to_num(before, nan=-1), np.nan_to_num(after, nan=-1)), "kernels changed"
from numba import njit

@njit
def twice(x):
    return 2 * x

assert twice(21) == 42  # LLVM pages back in when it is needed again
assert release_free_memory() in (True, False)
assert drop_library_text("no-such-library-here") == 0
print(freed_mb, rss0, rss1)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise/malloc_trim: Linux only")
def test_dropping_llvm_code_pages_frees_rss_and_kernels_still_run():
    out = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    freed_mb, rss0, rss1 = (int(x) for x in out.stdout.split()[-3:])
    assert freed_mb >= 20, f"only {freed_mb} MB of LLVM code was resident/dropped"  # ~50 MB measured
    assert rss1 < rss0 - 20 * 1024
