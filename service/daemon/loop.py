"""`Daemon`: ``ranging serve`` — source → processor → Zenoh + serial, status at 1 Hz, systemd, signals.

`Daemon.setup` assembles the parts that need no device (`service.daemon.assemble`), then opens
the devices in named steps: the frame source, the Zenoh session, the serial link, and the optional
outputs the configuration enables (`service.daemon.outputs`: ROS 2, Foxglove, the MCAP recording,
MAVLink on the serial link; all off by default). `Daemon.run`
runs the processor on each pair in the main thread; Zenoh and the serial link have their own
threads (the queryable is answered from the latest result, an immutable snapshot). The daemon runs
OpenCV single-threaded (see `Daemon.setup`).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sys
import threading
import time

import cv2

from firmware_link.link import SerialLink, monotonic_ms
from service.core.memory import drop_idle_library_pages, drop_library_text, release_free_memory
from service.core.model import StereoPair
from service.daemon.assemble import assemble, sim_ball_radius
from service.daemon.health import Health, heartbeat_state, serial_summary
from service.daemon.outputs import Outputs
from service.daemon.processor import FrameProcessor
from service.fusion import depth
from service.io import cameras as camera
from service.io import systemd
from service.io.pty_relay import PtyRelay
from service.io.zenoh_io import ZenohOutput
from service.wire import messages

log = logging.getLogger(__name__)

# systemd start timeout granted to each set-up step (EXTEND_TIMEOUT_USEC): the unit's
# TimeoutStartSec covers a normal start; a first start compiles the kernels (several times longer
# on a small ARM board) or renders the sim's loop.
STEP_ALLOWANCE_S = 300.0


def _ranging_command() -> str:
    """How to call ``ranging`` from a shell: the bare name when it is on PATH, else this venv's."""
    here = os.path.join(os.path.dirname(sys.executable), "ranging")
    on_path = shutil.which("ranging")
    if on_path and os.path.realpath(on_path) == os.path.realpath(here):
        return "ranging"
    return os.path.relpath(here) if os.path.exists(here) else "ranging"


class _SetupSteps:
    """The set-up's steps: each asks systemd for more time and says what it does; each is timed."""

    def __init__(self, phases: dict, env) -> None:
        self.phases = phases  # phase → seconds (logged)
        self.env = env
        self._clock = time.perf_counter()

    def step(self, text: str) -> None:
        systemd.starting(text, allow_s=STEP_ALLOWANCE_S, env=self.env)

    def done(self, name: str) -> None:
        now = time.perf_counter()
        self.phases[name] = now - self._clock
        self._clock = now


class Daemon:
    """``ranging serve``: source → processor → Zenoh + serial, status at 1 Hz, systemd, signals.

    Parameters
    ----------
    config : service.core.config.Config
    announce : callable, optional
        Called with lines for the user (the CLI prints them): endpoints, the demo's serial pty.
    env : mapping, optional
        Environment for sd_notify (default os.environ).
    """

    def __init__(self, config, *, announce=None, env=None) -> None:
        self.config = config
        self.announce = announce or (lambda line: log.info("%s", line))
        self.env = env
        self._stop = threading.Event()
        self.source = self.zenoh = self.link = self.relay = None
        self.twist = None  # the ROS 2 Twist input of [motion] (service.io.ros2_motion), when configured
        self.sim = None
        self.processor: FrameProcessor | None = None
        self.outputs = Outputs(config)  # opens nothing until setup
        self.health = Health(
            row_error_max_px=config.stereo.row_error_max_px, simulated=not config.cameras.left.startswith("v4l2:")
        )
        self.seq = 0
        self.status_sent = 0
        self.setup_timings_s: dict[str, float] = {}

    @property
    def counts(self) -> dict:
        """Pairs: frames (processed), dropped, bad_frames, skew_dropped, published, errors."""
        return self.health.counts

    @property
    def _last_error(self) -> str:
        return self.health.last_error

    @property
    def has_table(self) -> bool:
        return self.health.has_table

    @property
    def state(self) -> str:
        return self.health.state

    @property
    def detail(self) -> str:
        return self.health.detail

    # -- set-up -----------------------------------------------------------------------------

    def setup(self) -> None:
        """Assemble the parts, then open the source, Zenoh and the serial link (RangingError on failure)."""
        # One OpenCV thread: its worker pool busy-waits (sched_yield) between parallel jobs, which
        # costs CPU per pair on small images and saves the main thread nothing measurable. The
        # pipeline is single-threaded by design (numba kernels too).
        cv2.setNumThreads(1)
        steps = _SetupSteps(self.setup_timings_s, self.env)
        parts = assemble(self.config, progress=steps)
        self.sim = parts.sim
        if parts.sim is None and (radius := sim_ball_radius(self.config)) is not None:
            self.announce(
                f"replay: {self.config.cameras.left} is a recording of the sim: its balls' radius {radius:g} cm for "
                "the ball classes, as in the live run"
            )
        self.processor = parts.processor()
        self.health.has_table = parts.table is not None
        steps.done("processor")
        steps.step("loading the matcher's kernels (compiled once on a first start)")
        self.processor.warm_up()
        steps.done("warm-up")
        self._open_source(steps)
        self._open_zenoh(steps)
        self._open_serial(steps)
        self._open_outputs(steps, parts)
        release_free_memory()
        # what set-up touched of the libraries (LLVM's compiler, OpenCV's, Zenoh's, numpy's start):
        # dropped here, not in the loop (≈ 0.1 s of CPU: a paced source would skip pairs meanwhile);
        # the loop reads its part back, a page at a time
        freed = drop_idle_library_pages()
        log.info("library pages handed back after set-up: %d MB", freed)
        log.info("set-up: %s", ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in self.setup_timings_s.items()))
        self._announce_endpoints()

    def _open_source(self, steps: _SetupSteps) -> None:
        steps.step("opening the frame source (the sim renders its loop once on a first start)")
        cfg = self.config
        self.source = camera.open_pair_source(cfg.cameras, sim=self.sim, sim_config=cfg.sim)
        steps.done("source")

    def _open_zenoh(self, steps: _SetupSteps) -> None:
        steps.step("opening the Zenoh session")
        motion = self.processor.motion if self.processor is not None else None
        rates = motion.yaw_rate if motion is not None and self.config.motion.source == "zenoh" else None
        self.zenoh = ZenohOutput(self.config.zenoh, self.config.robot_id, self._range_handler, rates)
        if rates is not None and self.config.motion.twist_topic:  # [ros2] on (checked at load)
            self._twist_input(rates)
        steps.done("zenoh")

    def _twist_input(self, rates) -> None:
        """The yaw rate from a ROS 2 Twist topic too, on the Zenoh session (open now: peer, router)."""
        from service.io.ros2_motion import TwistInput

        if self.zenoh.session is None:
            log.warning("motion.twist_topic: the Zenoh session is not open yet; the Twist topic is not read")
            return
        cfg = self.config
        self.twist = TwistInput(
            self.zenoh.session, domain_id=cfg.ros2.domain_id, topic=cfg.motion.twist_topic, handler=rates
        )
        self.announce(f"motion: yaw rate from {cfg.motion.twist_topic} (geometry_msgs/msg/Twist, angular.z)")

    def _open_serial(self, steps: _SetupSteps) -> None:
        """The serial link on ``serial.url``; the demo without one makes a pseudo-terminal for it."""
        cfg = self.config
        url = cfg.serial.url
        if not url and cfg.demo:
            self.relay = PtyRelay()
            url = self.relay.service_path
            spec = "MAVLINK.md" if cfg.serial.protocol == "mavlink" else "PROTOCOL.md"
            self.announce(f"serial: {self.relay.user_path} (pseudo-terminal; frames per firmware_link/{spec})")
        if url:
            options = self.outputs.serial_options()  # MAVLink: no COBS preamble, inbound bytes read raw
            self.link = SerialLink(url, cfg.serial.baud, queue_frames=cfg.serial.queue_frames, **options)
            self.link.start()
        steps.done("serial")

    def _open_outputs(self, steps: _SetupSteps, parts) -> None:
        """ROS 2, Foxglove, the MCAP recording, MAVLink: those the configuration enables."""
        if not self.outputs.enabled:
            return
        steps.step("opening the outputs (ROS 2, Foxglove, recording, MAVLink)")
        self.outputs.open(parts, self.processor, zenoh=self.zenoh, link=self.link, announce=self.announce)
        steps.done("outputs")

    def _announce_endpoints(self) -> None:
        cfg = self.config
        endpoints = ", ".join(cfg.zenoh.listen) or "zenoh defaults"
        self.announce(
            f"zenoh: {cfg.zenoh.mode} on {endpoints}; keys ranging/{cfg.robot_id}/objects|sectors|status"
            + ("|sim/truth" if self.sim is not None else "")
            + f", liveliness token ranging/{cfg.robot_id}/alive, queryable ranging/{cfg.robot_id}/range"
            "?u=U;v=V or ?roi=X0,Y0,X1,Y1"
        )
        if cfg.zenoh.listen:
            self.announce(f"watch: {_ranging_command()} listen --robot {cfg.robot_id} --connect {cfg.zenoh.listen[0]}")

    def _range_handler(self, parameters: str) -> dict:
        if self.processor is None:
            raise ValueError("not ready")
        return self.processor.range_query(parameters)

    # -- the loop ---------------------------------------------------------------------------

    def request_stop(self, *_args) -> None:
        """Ask the loop to stop (signal handlers call this)."""
        self._stop.set()

    def run(self, *, duration_s: float | None = None, install_signals: bool = True) -> int:
        """Run until SIGTERM/SIGINT (or ``duration_s``); returns the exit code (0)."""
        if install_signals:
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
        if self.processor is None:
            self.setup()
        self.health.start()
        notifier = systemd.Notifier(env=self.env)
        systemd.ready(env=self.env)
        systemd.status("running: waiting for the first pair", env=self.env)
        end_s = None if duration_s is None else time.monotonic() + float(duration_s)
        next_status_s = time.monotonic()
        period_s = 1.0 / float(self.config.status_hz)
        max_skew_ns = int(self.config.cameras.max_skew_ms * 1e6)
        # no rate-limited watchdog: WATCHDOG=1 after every pair, when a service manager listens
        watchdog_each_pair = notifier.period_s is None and systemd.listening(env=self.env)
        try:
            while not self._stop.is_set():
                now_s = time.monotonic()
                if end_s is not None and now_s >= end_s:
                    break
                self.outputs.tick(now_s)
                if now_s >= next_status_s:
                    self._status(now_s, notify=True)
                    next_status_s = max(next_status_s + period_s, now_s + 0.5 * period_s)
                pair = self.source.read(timeout_s=min(0.1, max(0.0, next_status_s - now_s)))
                if pair is None:
                    if self._replay_over():
                        break
                    if self.health.stalled(time.monotonic()):  # say so now, not at the next tick
                        self._status(time.monotonic(), notify=True)
                        next_status_s = time.monotonic() + period_s
                    continue
                if max_skew_ns and abs(pair.skew_ns) > max_skew_ns:
                    self.health.skew_dropped()
                    continue
                first = self.counts["frames"] == 0
                self._handle(pair)
                if notifier.period_s is not None:
                    notifier.ping()
                elif watchdog_each_pair:
                    systemd.watchdog(env=self.env)
                if first and self.counts["frames"] == 1:
                    # the first pair is through: say so now (healthy), not up to a second later
                    self._status(time.monotonic(), notify=True)
                    next_status_s = time.monotonic() + period_s
        finally:
            self._shutdown()
        return 0

    def _replay_over(self) -> bool:
        """The source is a recording that ended (``cameras.loop = false``): say so once; the loop then stops."""
        status = self.source.status()
        if status.get("state") != "ended":
            return False
        self.announce(
            f"ranging: {status.get('detail')}: the recording is over, stopping (cameras.loop = true repeats it)"
        )
        return True

    def _handle(self, pair: StereoPair) -> None:
        """Process one pair and publish its objects and sectors (Zenoh, serial); a bad pair is counted."""
        self.outputs.pair(pair)
        try:
            result = self.processor.process(pair)
        except Exception as exc:  # one bad frame never stops the service: count, log (rate-limited), go on
            if self.health.bad_pair(pair.frame, exc):
                log.warning("dropped a bad pair: %s", self._last_error, exc_info=log.isEnabledFor(logging.DEBUG))
            return
        seq = self.seq
        self.seq += 1
        self._publish(seq, pair, result)
        done_ns = time.monotonic_ns()
        if self.counts["frames"] == 0:
            release_free_memory()  # after the first pair's one-off allocations (JIT code load, caches)
            drop_library_text("libllvmlite")
        self.health.published(done_ns, pair.mono_ns, pair.skew_ns)

    def _publish(self, seq: int, pair: StereoPair, result) -> None:
        objects = messages.objects_message(seq=seq, frame=pair.frame, stamp_ns=pair.stamp_ns, objects=result.estimates)
        scan = result.scan
        distances = None if scan is None else scan.distances_cm.tolist()  # for both the message and the frame
        sectors = (
            None
            if scan is None
            else messages.sectors_message(
                seq=seq,
                frame=pair.frame,
                stamp_ns=pair.stamp_ns,
                first_bearing_rad=scan.first_bearing_rad,
                step_rad=scan.step_rad,
                distances_cm=distances,
            )
        )
        truth = None if pair.truth is None else messages.truth_message(seq=seq, truth=pair.truth)
        self.zenoh.publish_pair(objects, sectors, truth)  # objects, sectors, sim/truth: back to back
        self.outputs.frame(seq, pair, result)
        if self.link is not None and self.outputs.mavlink is None:
            t_ms = (pair.mono_ns // 1_000_000) & 0xFFFFFFFF
            self.link.send_pair(  # the pair's frames in one write
                messages.serial_objects(result.estimates, self.processor.class_ids),
                None if scan is None else messages.serial_sectors(scan.first_bearing_rad, scan.step_rad, distances),
                t_ms,
            )

    # -- status -----------------------------------------------------------------------------

    def _status(self, now_s: float, *, notify: bool, final: bool = False) -> dict:
        """Assess the health, publish the status (Zenoh, the serial heartbeat, systemd's STATUS=)."""
        health = self.health
        fps, lat50, lat95, skew50 = health.window_summary(now_s)
        source_status = self.source.status() if self.source is not None else {"state": "closed"}
        health.absorb_source(source_status)
        zenoh_stats = self.zenoh.stats() if self.zenoh is not None else {"state": "closed"}
        link_stats = self.link.stats() if self.link is not None else None
        p = self.processor
        parts = p.status() if p is not None else {}  # floor, colour counters (issue 11)
        state, detail, bits = health.assess(
            source_status,
            zenoh_stats,
            link_stats,
            row_error_px=p.row_error_px if p is not None else None,
            row_compensation_px=p.row_compensation_px if p is not None else 0.0,
            floor=parts.get("floor"),
        )
        if final:
            detail = f"stopping ({detail})"
        health.state, health.detail = state, detail
        counters = dict(self.counts, bad_serial_frames=int(link_stats.get("bad_frames", 0)) if link_stats else 0)
        message = messages.status_message(
            stamp_ns=time.time_ns(),
            state=state,
            detail=detail,
            fps=fps,
            latency_ms=lat50,
            latency_p95_ms=lat95,
            skew_ms=skew50,
            serial=serial_summary(link_stats),
            cameras={k: v for k, v in source_status.items() if isinstance(v, (int, float, str, bool))},
            counters=counters,
            zenoh={k: v for k, v in zenoh_stats.items() if isinstance(v, (int, float, str, bool))},
            stereo=self._stereo_status(),
            **parts,
        )
        if self.outputs.enabled:
            message["serial"].update(self.outputs.serial_summary())
            message["outputs"] = self.outputs.stats()
        if self.zenoh is not None:
            self.zenoh.publish_status(message)
        self.outputs.status(message, state=state, final=final, frames=self.counts["frames"])
        if self.link is not None and self.outputs.mavlink is None:
            code = heartbeat_state(state, final=final, frames=self.counts["frames"])
            self.link.send_heartbeat(*messages.serial_heartbeat(code, fps, bits), monotonic_ms() & 0xFFFFFFFF)
        if notify:
            lat_text = f"{message['latency_ms']:.1f} ms" if message["latency_ms"] is not None else "-"
            systemd.status(
                f"{state}: {fps:.0f} fps, latency {lat_text}, {self.counts['frames']} pairs, "
                f"{self.counts['dropped']} dropped; {detail}",
                env=self.env,
            )
        health.end_window()
        self.status_sent += 1
        return message

    def _stereo_status(self) -> dict | None:
        """The matcher's part of the status: the rows' misalignment, its compensation, the range."""
        p = self.processor
        if p is None:
            return None
        nearest_cm = depth.nearest_measurable_cm(
            p.max_disparity, focal_px=p.rect.focal_px, baseline_cm=p.rect.baseline_cm
        )
        return {
            "row_error_px": None if p.row_error_px is None else float(p.row_error_px),
            "row_compensation_px": float(p.row_compensation_px),
            "max_disparity": int(p.max_disparity),
            "nearest_m": round(nearest_cm / 100.0, 3),
        }

    def _shutdown(self) -> None:
        systemd.stopping(env=self.env)
        try:
            if self.zenoh is not None or self.link is not None:
                self._status(time.monotonic(), notify=True, final=True)
        except Exception as exc:  # the final status is best effort; closing must still happen
            log.warning("final status not sent: %s", exc)
        self.outputs.close()  # before the link and the Zenoh session they write to
        for name in ("link", "zenoh", "source", "relay"):
            part = getattr(self, name)
            if part is None:
                continue
            try:
                t_close = time.monotonic()
                part.close()
                log.debug("closed %s in %.3f s", name, time.monotonic() - t_close)
            except Exception as exc:
                log.warning("closing %s: %s", name, exc)
            setattr(self, name, None)
