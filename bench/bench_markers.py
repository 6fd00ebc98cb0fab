"""Fiducial markers on rendered rigs: found rate, range and yaw errors; CPU against StereoBM.

    .venv/bin/python -m bench.bench_markers [--cases 60] [--seed 0] [--cpu-pairs 200] [--conditions webcam,dim,...]

Accuracy: per rig, ``--cases`` renders of a 20 cm AprilTag 36h11 (random id, range 0.4–3.5 m,
turned up to ±50°, bearing up to ±15°) in front of a textured wall, both views degraded as a
webcam's (`service.sim.degrade.degrade_webcam`); `service.detect.markers.MarkerDetector` (one
whole scan per pair) measures it. A case counts towards "found" when the whole board is in the
left view and the square spans ≥ 20 px (its largest image extent); range errors are relative to
the true range, yaw errors against the true turn (camera frame). Wrong ids are any id other than
the one printed. ``--conditions`` (default all of `CONDITIONS`): the light and optics before the
webcam's degradation: ``webcam`` as is; ``dim`` a dim room (gain 0.4: 40 % of the light, the same
sensor noise); ``gamma`` a dark, low-contrast exposure (gain 0.6, gamma 1.8, offset +25: the black
square's contrast to its margin a fraction of the bright case's); ``blur`` soft optics (σ 1.4 px
instead of 0.7).

CPU: the detector per pair on a stream of the 320×240 rig (a marker in view for 30 pairs, then 30
pairs without, and so on; ``--scan-every``, default the configuration's), against one StereoBM(13)
call on the same pairs in the same run (process time, one OpenCV thread).
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from service.core.config_markers import MarkersConfig
from service.detect.markers import MarkerDetector
from service.sim.degrade import Exposure, apply_exposure, degrade_webcam
from service.sim.markers import marker_plane, yaw_of_normal
from service.sim.render import TexturedPlane, render, stereo_rig

# (name, width, height, f_px, baseline_cm, max_disparity)
RIGS = [
    ("webcam 640x480 f554 B6", 640, 480, 554.0, 6.0, 96),
    ("webcam 320x240 f277 B6", 320, 240, 277.0, 6.0, 48),
    ("sim 320x240 f586 B16", 320, 240, 586.0, 16.0, 160),
    ("wide 480x360 f300 B10", 480, 360, 300.0, 10.0, 80),
]
SCAN_EVERY = MarkersConfig().scan_every  # [detect.markers] scan_every's default
# name → (exposure before the webcam's degradation or None, the optics' blur σ px)
CONDITIONS = {
    "webcam": (None, 0.7),
    "dim": (Exposure(gain=0.4), 0.7),
    "gamma": (Exposure(gain=0.6, gamma=1.8, offset=25.0), 0.7),
    "blur": (None, 1.4),
}


def _view(camera, prims, rng, condition):
    exposure, blur = CONDITIONS[condition]
    image = render(camera, prims)
    if exposure is not None:
        image = apply_exposure(image, exposure)
    return cv2.cvtColor(degrade_webcam(image, rng=rng, blur_sigma=blur), cv2.COLOR_BGR2GRAY)


def _scene(left, rng, *, range_cm, bearing, yaw, marker_id):
    plane, truth = marker_plane(left, range_cm=range_cm, bearing_deg=bearing, yaw_deg=yaw, marker_id=marker_id)
    c2w = left.camera_to_world
    wall = TexturedPlane(
        centre_cm=left.position_cm + 600.0 * c2w[:, 2],
        normal=-c2w[:, 2],
        axis_u=c2w[:, 0],
        size_cm=None,
        seed=int(rng.integers(1 << 30)),
        texel_cm=1.0,
    )
    return [plane, wall], plane, truth


def _in_view(camera, plane, margin=2.0):
    corners = plane.corners_cm()
    u, v, z = camera.project(corners)
    ok = bool(np.all(z > 0) and np.all(u >= margin) and np.all(u <= camera.width - 1 - margin))
    ok = ok and bool(np.all(v >= margin) and np.all(v <= camera.height - 1 - margin))
    return ok


def _span_px(camera, truth):
    """The black square's largest image extent, px."""
    plane, _ = marker_plane(camera, range_cm=truth[0], bearing_deg=truth[1], yaw_deg=truth[2])
    # the black square is the board shrunk by its margin: 8 of 12 cells for 36h11
    full = plane.corners_cm()
    centre = full.mean(axis=0)
    square = centre + (full - centre) * (8.0 / 12.0)
    u, v, _ = camera.project(square)
    return float(max(u.max() - u.min(), v.max() - v.min()))


def accuracy(cases: int, seed: int, conditions=tuple(CONDITIONS)) -> None:
    print(
        f"{'rig':26s} {'light':6s} {'cases':>5s} {'≥20px':>5s} {'found':>7s} {'wrong':>5s} {'range med':>9s} "
        f"{'p90':>6s} {'max':>6s} {'yaw med':>7s} {'both':>5s} {'stereo':>6s} {'size':>5s} {'disagree':>8s}"
    )
    all_err, all_yaw = [], []
    for (name, w, h, f, b, dmax), condition in ((r, c) for c in conditions for r in RIGS):
        rng = np.random.default_rng(seed)
        left, right = stereo_rig(f_px=f, baseline_cm=b, width=w, height=h, camera_height_cm=60.0, pitch_deg=0.0)
        det = MarkerDetector(focal_px=f, cx=left.cx, cy=left.cy, baseline_cm=b, max_disparity=dmax, size_cm=20.0)
        counted = found = wrong = 0
        errs, yaws, sources, disagree = [], [], {"both": 0, "stereo": 0, "size": 0}, 0
        for _ in range(cases):
            r = float(rng.uniform(40.0, 350.0))
            bearing = float(rng.uniform(-15.0, 15.0))
            yaw = float(rng.uniform(-50.0, 50.0))
            marker_id = int(rng.integers(0, 587))
            prims, plane, truth = _scene(left, rng, range_cm=r, bearing=bearing, yaw=yaw, marker_id=marker_id)
            if not _in_view(left, plane):
                continue
            span = _span_px(left, (r, bearing, yaw))
            li, ri = _view(left, prims, rng, condition), _view(right, prims, rng, condition)
            det.reset()
            got = det.detect(li, ri)
            wrong += sum(m.marker_id != marker_id for m in got)
            hit = [m for m in got if m.marker_id == marker_id]
            if span >= 20.0:
                counted += 1
                found += bool(hit)
            if hit:
                m = hit[0]
                errs.append(abs(m.range_cm - truth.range_cm) / truth.range_cm)
                yaws.append(abs(math.degrees(yaw_of_normal(m.normal) - truth.yaw_rad)))
                sources[m.source] += 1
                disagree += m.agree is False
        all_err += errs
        all_yaw += yaws
        e = np.array(errs) * 100.0
        print(
            f"{name:26s} {condition:6s} {cases:5d} {counted:5d} {100.0 * found / max(1, counted):6.1f}% {wrong:5d} "
            f"{np.median(e):8.2f}% {np.percentile(e, 90):5.2f}% {e.max():5.2f}% {np.median(yaws):6.2f}° "
            f"{sources['both']:5d} {sources['stereo']:6d} {sources['size']:5d} {disagree:8d}"
        )
    e = np.array(all_err) * 100.0
    print(
        f"{'all':33s} range median {np.median(e):.2f} %, p90 {np.percentile(e, 90):.2f} %, "
        f"yaw median {np.median(all_yaw):.2f}° over {len(e)} markers measured"
    )


def cpu(pairs: int, seed: int, scan_every: int = SCAN_EVERY) -> None:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    w, h, f, b, dmax = 320, 240, 277.0, 6.0, 48
    left, right = stereo_rig(f_px=f, baseline_cm=b, width=w, height=h, camera_height_cm=60.0, pitch_deg=0.0)
    views = []
    for k in range(40):
        prims, _, _ = _scene(left, rng, range_cm=80.0 + 5.0 * k, bearing=-10 + k * 0.5, yaw=20.0, marker_id=k)
        if k % 2:
            prims = prims[1:]
        li = cv2.cvtColor(degrade_webcam(render(left, prims), rng=rng), cv2.COLOR_BGR2GRAY)
        ri = cv2.cvtColor(degrade_webcam(render(right, prims), rng=rng), cv2.COLOR_BGR2GRAY)
        views.append((li, ri))
    # a stream: each rendered pair held for 30 pairs (a marker in view for 1 s at 30 fps, then 1 s none)
    stream = [views[(i // 30) % len(views)] for i in range(pairs)]
    det = MarkerDetector(
        focal_px=f, cx=left.cx, cy=left.cy, baseline_cm=b, max_disparity=dmax, size_cm=20.0, scan_every=scan_every
    )
    every = MarkerDetector(focal_px=f, cx=left.cx, cy=left.cy, baseline_cm=b, max_disparity=dmax, size_cm=20.0)
    bm = cv2.StereoBM_create(numDisparities=64, blockSize=13)
    t = {"markers": 0.0, "markers_every": 0.0, "bm": 0.0}
    for detector, key in ((det, "markers"), (every, "markers_every")):  # one detector a pass, StereoBM in each
        for li, ri in stream[:10]:
            detector.detect(li, ri), bm.compute(li, ri)
        detector.reset()
        for li, ri in stream:
            t0 = time.process_time()
            detector.detect(li, ri)
            t1 = time.process_time()
            bm.compute(li, ri)
            t2 = time.process_time()
            t[key] += t1 - t0
            t["bm"] += 0.5 * (t2 - t1)
    ms = {k: 1e3 * v / pairs for k, v in t.items()}
    print(
        f"CPU per pair, 320x240, {pairs} pairs (half with a marker): StereoBM(13) {ms['bm']:.3f} ms; "
        f"markers (scan_every {scan_every}) {ms['markers']:.3f} ms = {ms['markers'] / ms['bm']:.3f} × StereoBM; "
        f"markers (every pair scanned) {ms['markers_every']:.3f} ms = {ms['markers_every'] / ms['bm']:.3f} × StereoBM"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu-pairs", type=int, default=200)
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="the accuracy run's, comma-separated")
    ap.add_argument("--scan-every", type=int, default=SCAN_EVERY, help="the CPU run's scan_every")
    args = ap.parse_args()
    if not args.skip_accuracy:
        conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
        unknown = [c for c in conditions if c not in CONDITIONS]
        if unknown:
            ap.error(f"unknown condition(s) {', '.join(unknown)} (known: {', '.join(CONDITIONS)})")
        accuracy(args.cases, args.seed, conditions)
    if args.cpu_pairs:
        cpu(args.cpu_pairs, args.seed, args.scan_every)


if __name__ == "__main__":
    main()
