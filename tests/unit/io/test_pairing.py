"""`service.io.cameras.pairing.Pairer`: two free-running 30 fps streams at every phase offset
0-33 ms, with jitter, one camera dropping frames, different rates, frames out of order."""

from __future__ import annotations

import numpy as np
import pytest

from service.io.cameras.pairing import Pairer, TimedPair

PERIOD = 33_333_333  # 30 fps
HALF = PERIOD // 2 + 1  # 16.67 ms
T0 = 5_000_000_000


def stream(n: int, offset_ns: int = 0, *, period: int = PERIOD, jitter_ns: int = 0, seed: int = 0) -> list[int]:
    """Capture times of ``n`` frames of a camera free-running at ``period`` from ``offset_ns``."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(-jitter_ns, jitter_ns + 1, n) if jitter_ns else np.zeros(n, np.int64)
    return [T0 + offset_ns + k * period + int(e) for k, e in enumerate(noise)]


def run(left: list[int], right: list[int], *, pairer: Pairer | None = None, delay_ns: int = 0):
    """Feed both streams merged in arrival order (capture time + ``delay_ns`` for the right one:
    the order a grab loop sees them), each frame's data being (side, its index); then flush."""
    pairer = pairer or Pairer(period_ns=PERIOD)
    events = [(t, 0, "left", k, t) for k, t in enumerate(left)] + [
        (t + delay_ns, 1, "right", k, t) for k, t in enumerate(right)
    ]
    pairs: list[TimedPair] = []
    for _, _, side, k, t in sorted(events):
        pairs += pairer.feed(side, t, (side, k))
    pairs += pairer.flush()
    return pairs, pairer


def check_consistent(pairs, pairer, n_left, n_right):
    """Each frame used at most once, in order on both sides, and every frame accounted for."""
    lefts = [p.left[1] for p in pairs]
    rights = [p.right[1] for p in pairs]
    assert lefts == sorted(set(lefts)) and rights == sorted(set(rights))
    for p in pairs:
        assert p.left[0] == "left" and p.right[0] == "right"
        assert p.skew_ns == p.right_ns - p.left_ns
    c = pairer.counts
    assert c["paired"] == len(pairs)
    assert c["paired"] + c["unpaired_left"] + c["out_of_order_left"] == n_left
    assert c["paired"] + c["unpaired_right"] + c["out_of_order_right"] == n_right


@pytest.mark.parametrize("offset_ms", list(range(0, 34)))
def test_every_phase_offset_pairs_within_half_a_period_losing_nothing_needlessly(offset_ms):
    n = 90
    left, right = stream(n), stream(n, offset_ms * 1_000_000)
    pairs, pairer = run(left, right)
    check_consistent(pairs, pairer, n, n)
    skews = np.array([p.skew_ns for p in pairs])
    assert np.abs(skews).max() <= HALF, offset_ms
    assert np.abs(skews).max() <= 17_000_000  # the target
    # the nearer frames: right view after the left up to half a period, else the one before
    expected = offset_ms * 1_000_000 if offset_ms * 1_000_000 <= HALF else offset_ms * 1_000_000 - PERIOD
    assert np.all(skews == expected)
    # at most the one frame at each end that has no partner within half a period
    lost = pairer.counts["unpaired_left"] + pairer.counts["unpaired_right"]
    assert lost == (0 if expected >= 0 else 2)
    assert len(pairs) == n - (0 if expected >= 0 else 1)


@pytest.mark.parametrize("offset_ms", [0, 5, 12, 16, 17, 21, 28, 33])
def test_a_pair_is_emitted_as_soon_as_its_later_frame_arrives(offset_ms):
    """Both cameras at 30 fps: no pair waits for a further frame (no added latency)."""
    pairer = Pairer(period_ns=PERIOD)
    left, right = stream(60), stream(60, offset_ms * 1_000_000)
    events = sorted([(t, "left") for t in left] + [(t, "right") for t in right])
    waited = 0
    for t, side in events:
        for pair in pairer.feed(side, t, None):
            waited += max(pair.left_ns, pair.right_ns) != t
    assert waited == 0 and pairer.counts["paired"] >= 59


@pytest.mark.parametrize("offset_ms", [0, 4, 9, 14, 15, 16, 17, 18, 19, 25, 32])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jittered_capture_times(offset_ms, seed):
    """Timestamps jittered by up to ±1.5 ms (USB transfer): the pairing does not flip back and
    forth near half a period (each flip loses a frame). Measured over seeds 1-3 at offset 17 ms:
    76 of 1800 frames lost (258 deciding on the raw times), max |skew| 19.7 ms."""
    n, jitter = 300, 1_500_000
    left = stream(n, jitter_ns=jitter, seed=seed)
    right = stream(n, offset_ms * 1_000_000, jitter_ns=jitter, seed=seed + 100)
    pairs, pairer = run(left, right)
    check_consistent(pairs, pairer, n, n)
    skews = np.abs([p.skew_ns for p in pairs])
    assert skews.max() <= HALF + 3 * jitter
    lost = pairer.counts["unpaired_left"] + pairer.counts["unpaired_right"]
    near_half = abs(offset_ms - 16.7) < 3.1
    assert lost <= (0.1 * n if near_half else 2), (offset_ms, lost)


def test_smoothed_times_lose_fewer_frames_near_half_a_period_than_raw_ones():
    def lost(smoothing):
        total = 0
        for offset_ms in (16, 17, 18):
            for seed in (4, 5):
                pairer = Pairer(period_ns=PERIOD)
                pairer.SMOOTHING = smoothing  # 1.0: deciding on the raw times
                left = stream(300, jitter_ns=1_500_000, seed=seed)
                right = stream(300, offset_ms * 1_000_000, jitter_ns=1_500_000, seed=seed + 100)
                _, pairer = run(left, right, pairer=pairer)
                total += pairer.counts["unpaired_left"] + pairer.counts["unpaired_right"]
        return total

    assert lost(Pairer.SMOOTHING) < 0.5 * lost(1.0)


@pytest.mark.parametrize("offset_ms", [3, 14, 20, 30])
def test_one_camera_dropping_frames(offset_ms):
    """The left camera loses every 7th frame and a burst of 4: the right frames that had no near
    partner are dropped and counted, every other frame paired within half a period."""
    n = 200
    lost_left = {k for k in range(n) if k % 7 == 3} | {100, 101, 102, 103}
    left_all = stream(n)
    left = [t for k, t in enumerate(left_all) if k not in lost_left]
    right = stream(n, offset_ms * 1_000_000)
    pairs, pairer = run(left, right)
    check_consistent(pairs, pairer, len(left), n)
    assert max(abs(p.skew_ns) for p in pairs) <= HALF
    assert pairer.counts["unpaired_left"] <= 1  # every left frame kept has its partner (the first may not)
    assert len(pairs) >= len(left) - 1
    assert pairer.counts["unpaired_right"] == n - len(pairs)


def test_frames_arriving_late_pair_the_same():
    """The grab loop sees a camera's frame up to a period after its capture: the same pairs."""
    left, right = stream(100), stream(100, 11_000_000)
    at_once, _ = run(left, right)
    late, _ = run(left, right, delay_ns=PERIOD - 1)
    assert [(p.left_ns, p.right_ns) for p in late] == [(p.left_ns, p.right_ns) for p in at_once]


def test_different_rates_pair_each_slow_frame_with_the_nearest_fast_one():
    fast = stream(120)  # 30 fps
    slow = stream(60, 4_000_000, period=2 * PERIOD)  # 15 fps, 4 ms after every other fast frame
    pairs, pairer = run(fast, slow)
    check_consistent(pairs, pairer, 120, 60)
    assert len(pairs) == 60 and all(p.skew_ns == 4_000_000 for p in pairs)
    assert pairer.counts["unpaired_left"] == 60
    assert pairer.period_ns("right") == 2 * PERIOD and pairer.period_ns("left") == PERIOD


def test_a_silent_camera_holds_at_most_max_queue_frames():
    pairer = Pairer(period_ns=PERIOD, max_queue=3)
    for t in stream(20):
        assert pairer.feed("left", t, None) == []
    assert pairer.queued("left") == 3 and pairer.counts["unpaired_left"] == 17
    pairs = pairer.feed("right", stream(20)[-1] + 2_000_000, None)  # the right camera comes up
    assert len(pairs) == 1 and pairs[0].skew_ns == 2_000_000


def test_out_of_order_and_repeated_frames_are_dropped_and_counted():
    pairer = Pairer(period_ns=PERIOD)
    assert pairer.feed("left", T0, "a") == []
    assert pairer.feed("left", T0, "again") == [] and pairer.feed("left", T0 - 5, "older") == []
    assert pairer.counts["out_of_order_left"] == 2
    (pair,) = pairer.feed("right", T0 + 3_000_000, "b")
    assert (pair.left, pair.right, pair.skew_ns) == ("a", "b", 3_000_000)
    pairer.reset()  # a reopen: the clock may start over
    assert pairer.feed("right", 10, "c") == [] and pairer.counts["out_of_order_right"] == 0


def test_same_capture_times_pair_at_once():
    pairer = Pairer(period_ns=PERIOD)
    for k in range(5):
        assert pairer.feed("left", T0 + k * PERIOD, k) == []
        (pair,) = pairer.feed("right", T0 + k * PERIOD, k)
        assert pair.skew_ns == 0 and pair.left == pair.right == k


def test_bad_arguments():
    with pytest.raises(ValueError, match="period_ns"):
        Pairer(period_ns=0)
    with pytest.raises(ValueError, match="max_queue"):
        Pairer(period_ns=PERIOD, max_queue=1)
    with pytest.raises(ValueError, match="side"):
        Pairer(period_ns=PERIOD).feed("middle", 0, None)
