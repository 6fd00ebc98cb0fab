"""The daemon's counters and its state: ok, degraded or failed, and why.

`Health` keeps the pair counters, the last second's latencies and skews, the drops the source
reported, and decides the state from the parts' own reports (cameras, Zenoh, the serial link, the
rows' alignment, the floor's check); the health bits are those of the heartbeat
(firmware_link/PROTOCOL.md).
"""

from __future__ import annotations

import math
import time

from firmware_link import framing as fr

# the serial link's statistics that go into the status message
SERIAL_STATUS_KEYS = (
    "state",
    "url",
    "frames_sent",
    "frames_dropped",
    "bad_frames",
    "unknown_frames",
    "replayed",
    "out_of_order",
    "pings",
    "selection",
    "reconnects",
)


def percentile(values, q: float) -> float | None:
    """The ``q``-th percentile of ``values`` (None when there are none): ``np.percentile``'s
    default ("linear") to the bit, in plain Python (numpy's costs ≈ 0.1 ms a call on the status's
    few dozen values with cold caches; tests/unit/daemon/test_health_percentile.py compares them)."""
    if not values:
        return None
    ordered = [float(x) for x in values]
    if any(x != x for x in ordered):
        return math.nan  # numpy: a NaN anywhere makes the percentile NaN
    ordered.sort()
    index = (len(ordered) - 1) * (q / 100)  # numpy's virtual index (n - 1)·q
    below = math.floor(index)
    if index >= len(ordered) - 1:
        return ordered[-1]
    if index < 0:
        return ordered[0]
    gamma = index - below
    a, b = ordered[below], ordered[below + 1]
    diff = b - a
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma  # numpy's _lerp


def serial_summary(link_stats: dict | None) -> dict:
    """The status message's ``serial`` part: the link's statistics of `SERIAL_STATUS_KEYS` it gives."""
    if link_stats is None:
        return {"state": "none"}
    return {k: link_stats.get(k) for k in SERIAL_STATUS_KEYS if k in link_stats}


def heartbeat_state(state: str, *, final: bool, frames: int) -> int:
    """The heartbeat's state code: stopping at the end, starting until the first pair (unless failed)."""
    code = {"ok": fr.STATE_OK, "degraded": fr.STATE_DEGRADED, "failed": fr.STATE_FAILED}[state]
    if final:
        return fr.STATE_STOPPING
    if frames == 0:
        return fr.STATE_STARTING if state != "failed" else code
    return code


def floor_moved_text(floor: dict) -> str:
    """What the status says when the pair's floor disagrees with the table's or the mount's."""
    est = floor.get("estimate") or {}

    def pose(p: dict) -> str:
        h, pitch, roll = (float(p.get(k) or 0.0) for k in ("height_cm", "pitch_deg", "roll_deg"))
        return f"{h:.1f} cm high, pitch {pitch:.1f}°, roll {roll:.1f}°"

    source = floor.get("source")
    fix = {
        "table": "the table says {}: a camera moved since the table was built? rebuild it (`ranging table build`)",
        "mount": "[rig] says {}: correct rig.height_m / pitch_deg / roll_deg (or a camera moved)",
    }.get(source, "the " + str(source) + " says {}")
    return f"floor moved: the pair shows the camera {pose(est)}; " + fix.format(pose(floor))


class Health:
    """Counters and the state of the daemon.

    Parameters
    ----------
    row_error_max_px : float
        Rows misaligned by more than this (px) make the state degraded.
    simulated : bool
        The frames are not from V4L2 cameras (the heartbeat says so).
    """

    def __init__(self, *, row_error_max_px: float, simulated: bool) -> None:
        self.row_error_max_px = float(row_error_max_px)
        self.simulated = bool(simulated)
        self.has_table = False
        self.counts = {"frames": 0, "dropped": 0, "bad_frames": 0, "skew_dropped": 0, "published": 0, "errors": 0}
        self.window: list[tuple[float, float, float]] = []  # (mono_s, latency_ms, skew_ms) of the last second
        self.window_drops = {"skew": 0, "overload": 0}
        self._last_source_skipped = 0
        self._last_overload = 0
        self._last_skew_lost = 0
        self._last_link_dropped = 0
        self.last_pair_s: float | None = None
        self.started_s = time.monotonic()
        self.state = "ok"
        self.detail = "starting"
        self.last_error = ""
        self._last_warn_s = 0.0

    # -- events -----------------------------------------------------------------------------

    def start(self) -> None:
        """The loop starts now (the no-pair and every-pair-fails grace periods count from here)."""
        self.started_s = time.monotonic()

    def skew_dropped(self) -> None:
        """A pair dropped for its skew (above ``cameras.max_skew_ms``)."""
        self.counts["dropped"] += 1
        self.counts["skew_dropped"] += 1
        self.window_drops["skew"] += 1

    def bad_pair(self, frame: int, exc: Exception) -> bool:
        """A pair the processor refused; True when it is time to log it (at most every 5 s)."""
        self.counts["bad_frames"] += 1
        self.counts["dropped"] += 1
        self.last_error = f"frame {frame}: {exc}"
        now = time.monotonic()
        if now - self._last_warn_s > 5.0:
            self._last_warn_s = now
            return True
        return False

    def published(self, done_ns: int, mono_ns: int, skew_ns: int) -> None:
        """A pair published at ``done_ns`` (monotonic), taken at ``mono_ns`` with ``skew_ns``."""
        self.counts["frames"] += 1
        self.counts["published"] += 1
        self.last_pair_s = done_ns / 1e9
        self.window.append((done_ns / 1e9, (done_ns - mono_ns) / 1e6, skew_ns / 1e6))

    def stalled(self, now_s: float) -> bool:
        """Reported ok, but no pair for 0.7 s (past the first 1.5 s): the status should say so now."""
        last = self.last_pair_s if self.last_pair_s is not None else self.started_s
        return self.state == "ok" and now_s - last > 0.7 and now_s - self.started_s > 1.5

    def absorb_source(self, source_status: dict) -> None:
        """Count the pairs the source dropped before the pipeline saw them since the last call.

        Too slow (skipped, late, overwritten: overload), skew above the bound, wrong size or
        unreadable; the source reports running totals.
        """

        def total(keys):
            return sum(int(source_status.get(k, 0) or 0) for k in keys)

        overload = total(("skipped", "late", "overwritten"))
        lost = overload + total(("dropped_skew", "wrong_size", "unreadable"))
        skew_lost = total(("dropped_skew",))
        if lost > self._last_source_skipped:
            self.counts["dropped"] += lost - self._last_source_skipped
        if overload > self._last_overload:
            self.window_drops["overload"] += overload - self._last_overload
        if skew_lost > self._last_skew_lost:
            self.window_drops["skew"] += skew_lost - self._last_skew_lost
            self.counts["skew_dropped"] += skew_lost - self._last_skew_lost
        self._last_source_skipped, self._last_overload, self._last_skew_lost = lost, overload, skew_lost

    # -- the last second ------------------------------------------------------------------------

    def window_summary(self, now_s: float) -> tuple[float, float | None, float | None, float | None]:
        """Pairs published in the last second, their median and 95th-percentile latency (ms) and median skew (ms)."""
        cutoff = now_s - 1.0
        self.window = [w for w in self.window if w[0] >= cutoff]
        lat = [w[1] for w in self.window]
        skew = [w[2] for w in self.window]
        return float(len(self.window)), percentile(lat, 50), percentile(lat, 95), percentile(skew, 50)

    def end_window(self) -> None:
        """A status went out: the drops of the next one start from zero."""
        self.window_drops = {"skew": 0, "overload": 0}

    # -- the state ----------------------------------------------------------------------------

    def assess(
        self,
        source_status: dict,
        zenoh_stats: dict,
        link_stats: dict | None,
        *,
        row_error_px: float | None = None,
        row_compensation_px: float = 0.0,
        floor: dict | None = None,
    ) -> tuple[str, str, int]:
        """The state (ok, degraded, failed), what is wrong, and the heartbeat's health bits.

        Failed: every pair fails (past the first 2 s) or the cameras gave up; degraded: any part
        reports a problem (cameras, no pair for 0.7 s, skew drops, Zenoh, the serial link, the rows'
        misalignment, the floor moved: ``floor`` is `service.daemon.floor_watch.FloorWatch.status`).
        """
        bits = 0
        problems = []
        src_state = source_status.get("state", "ok")
        if src_state not in ("ok",):
            problems.append(f"cameras {src_state}: {source_status.get('detail', '')}".strip())
            if src_state in ("degraded", "failed", "closed"):
                left_bad = source_status.get("left", "missing") != "ok"
                right_bad = source_status.get("right", "missing") != "ok"
                bits |= (fr.HEALTH_LEFT_CAMERA if left_bad else 0) | (fr.HEALTH_RIGHT_CAMERA if right_bad else 0)
        now = time.monotonic()
        if src_state == "ok" and (self.last_pair_s is None or now - self.last_pair_s > 0.7):
            if now - self.started_s > 1.5:
                problems.append("no pair processed for %.1f s" % (now - (self.last_pair_s or self.started_s)))
                bits |= fr.HEALTH_LEFT_CAMERA | fr.HEALTH_RIGHT_CAMERA
        if self.window_drops["skew"]:
            bits |= fr.HEALTH_SKEW
            problems.append(f"{self.window_drops['skew']} pairs dropped for skew")
        if self.window_drops["overload"]:
            bits |= fr.HEALTH_OVERLOAD
        if not self.has_table:
            bits |= fr.HEALTH_NO_TABLE
        if zenoh_stats.get("state") not in ("connected", "alone"):
            bits |= fr.HEALTH_ZENOH
            problems.append(f"zenoh {zenoh_stats.get('state')}")
        if link_stats is not None:
            if link_stats.get("frames_dropped", 0) > self._last_link_dropped:
                bits |= fr.HEALTH_SERIAL_DROPS
            self._last_link_dropped = link_stats.get("frames_dropped", 0)
            if link_stats.get("state") != "connected":
                problems.append(f"serial {link_stats.get('state')}")
        if row_error_px is not None and abs(row_error_px) > self.row_error_max_px:
            fix = (
                f"compensated by {row_compensation_px:+.1f} px"
                if row_compensation_px
                else "set stereo.row_compensation = true to shift the right view meanwhile"
            )
            problems.append(
                f"rows misaligned by {row_error_px:+.2f} px (a camera moved since calibration?): recalibrate; {fix}"
            )
        if floor and floor.get("moved"):
            problems.append(floor_moved_text(floor))
        if self.simulated:
            bits |= fr.HEALTH_SIMULATED
        recent_bad = self.last_error and self.counts["frames"] == 0 and self.counts["bad_frames"] > 0
        if recent_bad and now - self.started_s > 2.0:
            return "failed", f"every pair fails: {self.last_error}", bits
        if src_state == "failed":  # the cameras gave up (cameras.fail_after_s): no distances at all
            return "failed", "; ".join(problems), bits
        if problems:
            return "degraded", "; ".join(problems), bits
        return "ok", "running", bits
