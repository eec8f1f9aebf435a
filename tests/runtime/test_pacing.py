"""Which vehicle samples start a tick (``--clock vehicle``): SampleCredit alone, on sample streams
like PX4's, then the pacer around it on the event loop."""

from __future__ import annotations

import asyncio
import random

import pytest

from flightctl.runtime.pacing import SampleCredit, VehicleClockPacer

PERIOD_S = 0.02


def _ticks(times_s, credit=None):
    credit = credit or SampleCredit(PERIOD_S)
    ticked = []
    for t in times_s:
        if credit.ready(t):
            credit.spend(t)
            ticked.append(t)
    return ticked


def _stream(intervals_ms, n, seed=0):
    rng, t, out = random.Random(seed), 0.0, []
    for _ in range(n):
        out.append(round(t, 3))
        t += rng.choice(intervals_ms) / 1000.0
    return out


def _jittered(period_ms, phase_ms, jitter_ms, n, seed=0):
    """A stream on its own schedule (its phase is the vehicle's, not ours), each sample early or late
    by some jitter (PX4's stream scheduler)."""
    rng = random.Random(seed)
    return [round((k * period_ms + phase_ms + rng.choice(jitter_ms)) / 1000.0, 3) for k in range(n)]


def test_a_jittered_stream_at_the_loop_rate_ticks_on_every_sample():
    # PX4 in lockstep at speed factor 5, measured on its ATTITUDE stream: 16, 20 or 24 ms apart
    # (1 : 2 : 1, a schedule of 20 ms with each sample 2 ms early or late), at any phase
    for phase_ms in range(2, 20, 2):
        samples = _jittered(20, phase_ms, (-2, 2), 3000)
        assert _ticks(samples) == samples, phase_ms
    # the rule it replaces (the sample nearest each boundary of a fixed grid) skipped periods when
    # the stream's phase fell half a period off the grid
    samples = _jittered(20, 10, (-2, 2), 3000)
    skipped, nxt = 0, 0.0
    prev = None
    for t in samples:
        if t + 1e-6 >= nxt:
            if prev is not None:
                skipped += round((t - prev) / PERIOD_S) - 1
            nxt, prev = (round(t / PERIOD_S) + 0.5) * PERIOD_S, t
    assert skipped > 300


def test_a_faster_stream_is_thinned_to_the_loop_rate():
    for intervals in ((4,), (10,), (8, 12), (4, 8, 12)):
        samples = _stream(intervals, 5000, seed=1)
        ticked = _ticks(samples)
        rate_hz = (len(ticked) - 1) / (ticked[-1] - ticked[0])
        assert 47.0 < rate_hz < 50.1, (intervals, rate_hz)
        # never a burst: two ticks at least (threshold - (cap - 1)) periods apart
        assert min(b - a for a, b in zip(ticked, ticked[1:])) >= 0.5 * PERIOD_S - 1e-9


def test_a_slower_or_gappy_stream_ticks_on_every_sample_and_never_catches_up():
    samples = _stream((30, 40, 100), 500)
    assert _ticks(samples) == samples
    # after a long gap the credit is capped: the next two samples 8 ms apart give one tick, not two
    credit = SampleCredit(PERIOD_S)
    assert _ticks([0.0, 1.0, 1.008, 1.020], credit) == [0.0, 1.0, 1.020]


def test_an_early_sample_waits_for_the_next():
    # 0.059 after a tick at 0.040 is due (the old grid rule's case: it missed 0.060 and waited for 0.081)
    assert _ticks([0.0, 0.020, 0.040, 0.059, 0.081]) == [0.0, 0.020, 0.040, 0.059, 0.081]
    # 8 ms after a tick is too early; the sample after it takes the period
    assert _ticks([0.0, 0.020, 0.028, 0.040]) == [0.0, 0.020, 0.040]


def test_a_vehicle_reboot_restarts_the_credit():
    assert _ticks([100.0, 100.02, 0.0, 0.02, 0.04]) == [100.0, 100.02, 0.0, 0.02, 0.04]


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="threshold"):
        SampleCredit(PERIOD_S, threshold=0.5, cap=1.6)  # a cap this large would let two ticks share a sample burst


def test_the_pacer_ticks_once_per_ready_sample_on_the_event_loop():
    state = {"t": 0.0}

    async def fly():
        pacer = VehicleClockPacer("vehicle", PERIOD_S, lambda: state["t"], lambda: 0.0, lambda: False, 10.0)
        ticks = []

        async def consume():
            async for tick in pacer:
                ticks.append(state["t"])

        task = asyncio.create_task(consume())
        for t in _stream((4, 16, 20, 24), 400, seed=2):
            state["t"] = t
            pacer.on_attitude(t, 0.0)
            for _ in range(10):  # the reader's next datagram after the loop had its turn
                await asyncio.sleep(0)
        pacer.stop()
        await task
        return ticks, pacer.stats

    ticks, stats = asyncio.run(fly())
    assert stats.ticks == len(ticks) and stats.recovered_ticks == 0
    assert min(b - a for a, b in zip(ticks, ticks[1:])) >= 0.5 * PERIOD_S - 1e-9
    rate_hz = (len(ticks) - 1) / (ticks[-1] - ticks[0])
    assert 45.0 < rate_hz < 50.1, rate_hz


def test_a_trigger_racing_the_recovery_timeout_ticks_its_sample_once(monkeypatch):
    """Under load the event loop can run the wall-time recovery timeout and the reader's trigger
    for a new sample in one turn: the pacer then saw both (a PX4 flight recorded two ticks on one
    sample, 0.8 ms apart, beside a busy core). Simulated here by a wait that times out just as
    the trigger arrives; every tick must be on a newer vehicle time."""
    import flightctl.runtime.pacing as pacing

    state = {"t": 0.0, "raced": 0}
    race_after = {0.1, 0.2, 0.3}  # the wait after the tick on these samples times out as a sample comes
    real_timeout = asyncio.timeout

    class TimedOutAsTheSampleCame:
        async def __aenter__(self):
            raise TimeoutError

        async def __aexit__(self, *exc):
            return False

    async def fly():
        pacer = VehicleClockPacer("vehicle", PERIOD_S, lambda: state["t"], lambda: 0.0, lambda: False, 10.0)

        def racing_timeout(delay):
            if state["t"] in race_after:
                race_after.discard(state["t"])
                state["raced"] += 1
                state["t"] = round(state["t"] + PERIOD_S, 6)  # the sample arrives as the wait ends
                pacer.on_attitude(state["t"], 0.0)
                return TimedOutAsTheSampleCame()
            return real_timeout(delay)

        monkeypatch.setattr(pacing.asyncio, "timeout", racing_timeout)
        ticks = []

        async def consume():
            async for tick in pacer:
                ticks.append(state["t"])

        task = asyncio.create_task(consume())
        for _ in range(20):
            state["t"] = round(state["t"] + PERIOD_S, 6)
            pacer.on_attitude(state["t"], 0.0)
            for _ in range(10):
                await asyncio.sleep(0)
        pacer.stop()
        await task
        return ticks, pacer.stats

    ticks, stats = asyncio.run(fly())
    assert state["raced"] == 3
    assert all(b > a for a, b in zip(ticks, ticks[1:])), ticks
    assert stats.recovered_ticks == 0 and len(ticks) == 23
