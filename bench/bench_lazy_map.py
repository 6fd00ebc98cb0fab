"""CPU per pair of the daemon's matcher call with the dense map made at once or only when read.

    .venv/bin/python -m bench.bench_lazy_map

`cbma_stages(keep=False, refine=False, temporal=...)` as `FrameProcessor` calls it (160
disparities), on 30 rendered pairs of `tests.support.daemon_scenes` rig 0 with two balls, eager
(``lazy=False``) and lazy (``lazy=True``, the map never read) in alternating batches, best of
12; OpenCV StereoBM(13) 320x240/64 in the same batches for the ratio (bench/README.md).
"""

from __future__ import annotations

import time


def main() -> int:
    import cv2
    import numpy as np

    from service.stereo import matcher as stereo
    from service.stereo.temporal import TemporalState
    from tests.support import daemon_scenes as scenes

    cv2.setNumThreads(1)
    setup, rng = scenes.rig(0), np.random.default_rng(1)
    seq = []
    for _ in range(30):
        centres = scenes.ball_positions(setup["left"], rng, right=setup["right"], n=2)
        left, right = scenes.render_pair(setup, centres, rng)
        seq.append((cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)))
    bm = cv2.StereoBM_create(64, 13)
    kw = dict(max_disparity=160, window=13, keep=False, refine=False)
    res = {True: [], False: [], "bm": []}
    for _ in range(12):
        for lazy in (False, True):
            state = TemporalState()
            t0 = time.thread_time()
            for left, right in seq:
                stereo.cbma_stages(left, right, temporal=state, lazy=lazy, **kw)
            res[lazy].append(1e3 * (time.thread_time() - t0) / len(seq))
        t0 = time.thread_time()
        for left, right in seq[:10]:
            bm.compute(left, right)
        res["bm"].append(1e3 * (time.thread_time() - t0) / 10)
    eager, lazy, bm_ms = min(res[False]), min(res[True]), min(res["bm"])
    print(
        f"matcher eager {eager:.3f} ms, lazy {lazy:.3f} ms a pair (ratio {lazy / eager:.3f}); saved "
        f"{eager - lazy:.3f} ms = {(eager - lazy) / bm_ms:.3f} StereoBM calls (StereoBM(13) {bm_ms:.3f} ms)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
