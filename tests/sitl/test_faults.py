"""Fault injection (``sitl --faults FILE``) against a real SITL over real UDP, in lockstep.

Every test drives the SITL with a lockstep client (one datagram up per batch: any commands, a
TIMESYNC when asked, the setpoint), so runs are reproducible from the seed and every
measurement is in simulated time. Waits are polled conditions; bounds carry headroom over what
was measured (the figures are printed with ``-s``). Statistical checks use 4 sigma of the
binomial spread for the number of datagrams counted, computed in the test (so with the fixed
seed the result is fixed, and the bound says how surprising a failure would be).

Most tests use :class:`~sitl.runner.SitlThread` (the same CLI arguments, in process) so that the
physics can be read directly where the effect is physical (mass, motor thrust, wind, truth);
the fault-log test uses a :class:`~sitl.runner.SitlProcess` (the console script path).
"""

from __future__ import annotations

import contextlib
import json
import math
import select
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.mavlink import codec
from sitl.client import LockstepClient
from sitl.mavlink.codec import MAV
from sitl.autopilot.commander import custom_mode_of
from sitl.runner import SitlProcess, SitlThread
from sitl.faults.scenario import FIELDS, KINDS, FaultFileError, load_scenario

pytestmark = pytest.mark.sitl

FAULTS_DIR = Path(__file__).resolve().parents[2] / "faults"
PERIOD_MS = 20                       # --lockstep-period
PHYSICS_MS = 2.5                     # 400 Hz: events and latency releases land on these steps
HOVER_THRUST = 0.305                 # 5.96 kg


# ------------------------------------------------------------------------------ helpers
def toml_value(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return repr(v)


def write_scenario(path: Path, faults: list[dict], name: str = "test", **top) -> Path:
    lines = [f"name = {json.dumps(name)}"] + [f"{k} = {toml_value(v)}" for k, v in top.items()]
    for f in faults:
        lines.append("\n[[fault]]")
        lines += [f"{k} = {toml_value(v)}" for k, v in f.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class Client(LockstepClient):
    """The reference client, recording every datagram in arrival order; everything it sends
    for a batch goes out in one datagram (commands, an optional TIMESYNC, the setpoint)."""

    def __init__(self, port: int, **kw):
        super().__init__(port, **kw)
        self.rx: list[tuple[bytes, list]] = []
        self.timesync = False
        self.ts_sent: list[int] = []               # ts1 (ns) = the batch time we answered
        self.ts_replies: list[tuple[int, int]] = []  # (ts1, tc1 = SITL sim time handled, ns)
        self.texts: list[tuple[int, str, int]] = []  # (severity, text, batch ms)
        self.answered_ms: int | None = None          # the batch our last setpoint answered

    def _recv(self, timeout_s: float) -> list:
        r, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        out = []
        if not r:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.remote = addr
            msgs = [m for m in codec.parse_datagram(self.mav, data)[0]
                    if not m.get_type().startswith("UNKNOWN")]     # see test_garbage
            self.rx.append((data, msgs))
            out.extend(msgs)
        return out

    def _on(self, m) -> bool:
        t = m.get_type()
        if t == "SYSTEM_TIME" and m.time_boot_ms == self.answered_ms:
            # the SITL repeats a terminator every 50 ms of wall time until a reply arrives; on
            # this link a reply is never lost (a fault drops its data, yet it releases the step),
            # so a repeat only means we were slow (a busy machine): answering it too would send
            # one more datagram through the up faults, and their draws would hang on wall time
            self.last[t] = m
            return False
        if t == "TIMESYNC" and m.tc1 != 0:
            self.ts_replies.append((m.ts1, m.tc1))
        elif t == "STATUSTEXT":
            self.texts.append((m.severity, m.text, self.time_boot_ms))
        return super()._on(m)

    def _send_setpoint(self) -> None:
        if not self.streaming:
            return
        self.answered_ms = self.time_boot_ms
        if self.timesync:
            ts1 = self.time_boot_ms * 1_000_000
            self._pending.append(self.mav.timesync_encode(0, ts1))
            self.ts_sent.append(ts1)
        frames: list[bytes] = []
        self.send = lambda msg: frames.append(msg.pack(self.mav))
        try:
            super()._send_setpoint()
        finally:
            del self.send
        if self.remote is not None and frames:
            self.sock.sendto(b"".join(frames), self.remote)

    # -------------------------------------------------------------- what arrived
    def batch_log(self) -> list[tuple[int, list[tuple[bytes, list]]]]:
        """(batch end time_boot_ms, datagrams of that batch) from the terminators.

        A terminator that repeats the last one is the SITL saying it again while it waits for
        our reply (every ``LOCKSTEP_RESEND_S`` of wall time: a busy machine answers late), not
        a batch: what arrives around it belongs to the next batch, as without the repeat."""
        out, pending = [], []
        for data, msgs in self.rx:
            if msgs and msgs[-1].get_type() == "SYSTEM_TIME":
                # (a terminator that ends a datagram of other frames ends their batch too)
                if len(msgs) > 1:
                    pending.append((data, msgs[:-1]))
                elif out and msgs[0].time_boot_ms == out[-1][0]:
                    continue
                out.append((msgs[-1].time_boot_ms, pending))
                pending = []
            else:
                pending.append((data, msgs))
        return out

    def received(self, kind: str) -> list:
        return [m for _, msgs in self.rx for m in msgs if m.get_type() == kind]


def fault_events(sitl) -> list[dict]:
    return sitl.server.faults.events


@pytest.fixture
def faulty(tmp_path):
    """open(faults, ...) -> (sitl, client, log path): a lockstep SITL with a fault file."""
    with contextlib.ExitStack() as stack:
        def open_(faults: list[dict], extra_args=(), seed: int = 0, process: bool = False,
                  name: str = "faults"):
            path = write_scenario(tmp_path / f"{name}.toml", faults)
            log = tmp_path / f"{name}.jsonl"
            cls = SitlProcess if process else SitlThread
            sitl = stack.enter_context(cls(
                speed="max", lockstep=True, gcs=False, seed=seed, lockstep_timeout_s=2.0,
                extra_args=["--faults", str(path), "--fault-log", str(log), *extra_args]))
            c = stack.enter_context(Client(sitl.client_port, target_system=sitl.system_id))
            c.wait_connected()
            return sitl, c, log
        yield open_


def enter_offboard(c: Client, setpoint=("attitude", (1.0, 0.0, 0.0, 0.0), 0.0)) -> int:
    """OFFBOARD (on the ground is fine: the link faults need no flight); returns the
    reference time (ms): the batch after which the SITL handled the mode switch."""
    c.setpoint = setpoint
    c.run_for(0.1)
    t_before = c.time_boot_ms
    assert c.set_mode("OFFBOARD") == MAV.MAV_RESULT_ACCEPTED
    # command() sends it with the answer to the next batch
    return handled_ms(t_before + PERIOD_MS)


def handled_ms(batch_ms: float) -> float:
    """When the SITL handles what a client sends in answer to the batch ending at ``batch_ms``: at
    the end of the next batch, which it computed while waiting for the answer (its commander tick,
    the first thing that answer can act on, comes last in a batch)."""
    return batch_ms + PERIOD_MS


def up_window(ts1_ns: int, lo_ms: float, hi_ms: float) -> bool:
    """A TIMESYNC request stamped ``ts1_ns`` (its batch) reached the SITL in [lo_ms, hi_ms)."""
    return lo_ms <= handled_ms(ts1_ns / 1e6) < hi_ms


def takeoff_to_offboard(c: Client, setpoint, alt_m: float = 5.0) -> int:
    c.run_for(1.2)
    c.set_param("MIS_TAKEOFF_ALT", alt_m)
    assert c.arm() == MAV.MAV_RESULT_ACCEPTED and c.takeoff() == MAV.MAV_RESULT_ACCEPTED
    assert c.wait_until(lambda c: c.mode == custom_mode_of("AUTO.LOITER")
                        and c.position_ned_m[2] < -(alt_m - 0.4), 15.0)
    c.run_for(1.0)
    return enter_offboard(c, setpoint)


def four_sigma(p: float, n: int) -> float:
    return 4.0 * math.sqrt(p * (1.0 - p) / n)


def stamps(msgs, lo_ms: float, hi_ms: float) -> list[int]:
    return [m.time_boot_ms for m in msgs if lo_ms <= m.time_boot_ms < hi_ms]


# ------------------------------------------------------------------------------ link faults
DOWN_WINDOW = (0.5, 10.0)           # start_s, duration_s: the down fault, TIMESYNC off
UP_WINDOW = (11.0, 10.0)            # the up fault, TIMESYNC on (replies unfaulted)


def two_windows(kind: str, **fields) -> list[dict]:
    """The same fault down, then up: a round trip (TIMESYNC) crosses only one of them."""
    return [{"kind": kind, "start_s": DOWN_WINDOW[0], "duration_s": DOWN_WINDOW[1],
             "direction": "down", **fields},
            {"kind": kind, "start_s": UP_WINDOW[0], "duration_s": UP_WINDOW[1],
             "direction": "up", **fields}]


def run_two_windows(c: Client, ref: int) -> tuple[tuple[float, float], tuple[float, float]]:
    down = (ref + DOWN_WINDOW[0] * 1000, ref + sum(DOWN_WINDOW) * 1000)
    up = (ref + UP_WINDOW[0] * 1000, ref + sum(UP_WINDOW) * 1000)
    c.run_until_ms(int(up[0]) - 200)
    c.timesync = True
    c.run_until_ms(int(up[1]) + 200)
    return down, up


def test_loss_down_and_up_fractions(faulty):
    """20 % loss. Down: ATTITUDE (100 Hz, one per datagram) stamps missing; up: TIMESYNC
    requests (one per datagram, with the setpoint) not answered."""
    p = 0.2
    sitl, c, _ = faulty(two_windows("loss", fraction=p))
    ref = enter_offboard(c)
    (lo, hi), (ulo, uhi) = run_two_windows(c, ref)
    got = set(stamps(c.received("ATTITUDE"), lo, hi))
    expected = int(DOWN_WINDOW[1] * 100)
    down = 1.0 - len(got) / expected
    assert set(stamps(c.received("ATTITUDE"), ref, lo)) >= set(range(ref + 10, int(lo), 10))
    asked = [t for t in c.ts_sent if up_window(t, ulo, uhi)]
    answered = {ts for ts, _ in c.ts_replies}
    up = 1.0 - sum(t in answered for t in asked) / len(asked)
    assert all(t in answered for t in c.ts_sent if handled_ms(t / 1e6) < ulo)
    d = sitl.server.drop_counters()
    print(f"\nloss 0.2: down {down:.3f} of {expected} ATTITUDE, up {up:.3f} of {len(asked)} "
          f"TIMESYNC; lockstep timeouts {d['lockstep_timeouts']}")
    assert abs(down - p) <= four_sigma(p, expected)
    assert abs(up - p) <= four_sigma(p, len(asked))
    # a lost setpoint still released its step: one period per batch, never a timeout
    ends = [t for t, _ in c.batch_log() if ulo <= t < uhi]
    assert {b - a for a, b in zip(ends, ends[1:])} == {PERIOD_MS}
    assert d["lockstep_timeouts"] == 0


def test_latency_in_sim_time_down_and_up(faulty):
    """100 +- 20 ms each way, measured in simulated time: down, a datagram stamped t arrives
    in the batch ending at ceil(t + delay); up, a TIMESYNC that reaches the SITL at
    handled_ms(t) (t its batch) is handled delay later (its tc1), on the next physics step."""
    mean, jit, start, dur = 0.1, 0.02, 0.5, 5.0
    sitl, c, _ = faulty([{"kind": "latency", "start_s": start, "duration_s": dur,
                          "mean_s": mean, "jitter_s": jit}])
    ref = enter_offboard(c)
    c.timesync = True
    c.run_until_ms(ref + int((start + dur + 1.0) * 1000))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    delays = {"before": [], "during": [], "after": []}
    for end, dgrams in c.batch_log():
        for _, msgs in dgrams:
            for m in msgs:
                if m.get_type() == "ATTITUDE":
                    t = m.time_boot_ms
                    key = "before" if t < lo else ("during" if t < hi else "after")
                    delays[key].append(end - t)
    up = [tc1 / 1e6 - handled_ms(ts1 / 1e6) for ts1, tc1 in c.ts_replies
          if lo <= handled_ms(ts1 / 1e6) < hi]
    d = delays["during"]
    print(f"\nlatency 100+-20 ms: down {min(d)}..{max(d)} ms (mean {statistics.mean(d):.1f}, "
          f"n {len(d)}), up {min(up):.1f}..{max(up):.1f} ms (n {len(up)}); before "
          f"{min(delays['before'])}..{max(delays['before'])} ms")
    assert len(d) == dur * 100                        # delayed, none lost
    assert max(delays["before"]) < PERIOD_MS and max(delays["after"]) < PERIOD_MS
    lo_ms, hi_ms = (mean - jit) * 1000, (mean + jit) * 1000
    assert lo_ms - 1e-6 <= min(d) and max(d) <= hi_ms + PERIOD_MS + PHYSICS_MS
    assert lo_ms - 1e-6 <= min(up) and max(up) <= hi_ms + PHYSICS_MS
    assert max(up) - min(up) > jit * 1000             # the jitter is there (+-20 ms)
    # delayed setpoints still released their steps at once: locked throughout
    assert sitl.server.drop_counters()["lockstep_timeouts"] == 0
    ends = [t for t, _ in c.batch_log() if lo <= t < hi + 200]
    assert {b - a for a, b in zip(ends, ends[1:])} == {PERIOD_MS}


def test_duplicate_down_and_up(faulty):
    p = 0.2
    sitl, c, _ = faulty(two_windows("duplicate", fraction=p))
    ref = enter_offboard(c)
    (lo, hi), (ulo, uhi) = run_two_windows(c, ref)
    att = stamps(c.received("ATTITUDE"), lo, hi)
    twice = len(att) - len(set(att))
    asked = [t for t in c.ts_sent if up_window(t, ulo, uhi)]
    replies = [ts for ts, _ in c.ts_replies if up_window(ts, ulo, uhi)]
    up_twice = len(replies) - len(set(replies))
    print(f"\nduplicate 0.2: down {twice}/{len(set(att))}, up {up_twice}/{len(asked)}")
    assert len(set(att)) == DOWN_WINDOW[1] * 100 and set(replies) == set(asked)   # none lost
    assert abs(twice / len(set(att)) - p) <= four_sigma(p, len(set(att)))
    assert abs(up_twice / len(asked) - p) <= four_sigma(p, len(asked))
    before = stamps(c.received("ATTITUDE"), ref, lo)
    assert len(before) == len(set(before))
    # every duplicated datagram (ATTITUDE or not) arrived twice in a row, byte for byte
    # (but the lockstep terminator, which the SITL says again, the same frame, while it waits)
    repeats = sum(a[0] == b[0] and bool(b[1]) and b[1][-1].get_type() != "SYSTEM_TIME"
                  for a, b in zip(c.rx, c.rx[1:]))
    assert repeats == sitl.server.fault_counters()["down_duplicate_duplicated"]
    assert up_twice == sitl.server.fault_counters()["up_duplicate_duplicated"]


def _seq_behind(a: int, b: int) -> bool:
    """MAVLink seq a is older than b (mod 256)."""
    return ((a - b + 128) % 256) - 128 < 0


def test_reorder_down_and_up(faulty):
    """A held datagram arrives right after the next one. Down: seen from the MAVLink sequence
    numbers (a datagram starting behind the previous one's last frame); up: TIMESYNC replies
    out of order. p = held / (datagrams - held): the overtaking datagram is never held. What
    the client sees is what the SITL counted (a datagram still held when the fault ends goes
    out in order: at most one fewer seen)."""
    p = 0.2
    sitl, c, _ = faulty(two_windows("reorder", fraction=p))
    ref = enter_offboard(c)
    (lo, hi), (ulo, uhi) = run_two_windows(c, ref)
    held = n = 0
    last_seq = None
    for data, msgs in c.rx:
        if not msgs:
            continue
        first, last = msgs[0].get_seq(), msgs[-1].get_seq()
        timed = [m.time_boot_ms for m in msgs if hasattr(m, "time_boot_ms")
                 and m.get_type() not in ("SYSTEM_TIME", "STATUSTEXT")]
        if timed and lo <= min(timed) < hi:
            n += 1
            if last_seq is not None and _seq_behind(first, last_seq):
                held += 1
        if last_seq is None or not _seq_behind(last, last_seq):
            last_seq = last
    down = held / (n - held)
    order = [ts for ts, _ in c.ts_replies if up_window(ts, ulo, uhi)]
    up_held = sum(b < a for a, b in zip(order, order[1:]))
    up = up_held / (len(order) - up_held)
    counters = sitl.server.fault_counters()
    print(f"\nreorder 0.2: down {held} held of {n} ({down:.3f}), up {up_held} of {len(order)} "
          f"({up:.3f}); SITL counted {counters}")
    assert counters["down_reorder_held"] - held in (0, 1)
    assert counters["up_reorder_held"] - up_held in (0, 1)
    assert abs(down - p) <= four_sigma(p, n - held)
    assert abs(up - p) <= four_sigma(p, len(order) - up_held)
    assert sorted(order) == sorted(t for t in c.ts_sent if up_window(t, ulo, uhi))


def test_garbage_toward_the_client_and_the_vehicle(faulty):
    """50 Hz of random datagrams (1..200 bytes) each way for 2 s: exactly 100 reach the
    client, carrying no known message (pymavlink passes frames of unknown message ids
    through unchecked: it has no CRC extra for them, so the client ignores UNKNOWN_*);
    toward the vehicle each is counted as junk and the SITL keeps answering."""
    rate, start, dur, max_bytes = 50.0, 0.5, 2.0, 200
    sitl, c, _ = faulty([{"kind": "garbage", "start_s": start, "duration_s": dur,
                          "rate_hz": rate, "max_bytes": max_bytes, "direction": "both"}])
    ref = enter_offboard(c)
    c.timesync = True
    junk0 = sum(v for k, v in sitl.server.drop_counters().items()
                if k in ("rx_garbage", "rx_bad_crc"))
    c.run_until_ms(ref + int((start + dur + 0.5) * 1000))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    garbage = [(end, data) for end, dgrams in c.batch_log() for data, msgs in dgrams if not msgs]
    junk = sum(v for k, v in sitl.server.drop_counters().items()
               if k in ("rx_garbage", "rx_bad_crc")) - junk0
    print(f"\ngarbage 50 Hz x 2 s: client got {len(garbage)} junk datagrams "
          f"({min(len(d) for _, d in garbage)}..{max(len(d) for _, d in garbage)} bytes); "
          f"the SITL counted {junk} rejects; {sitl.server.fault_counters()}")
    assert len(garbage) == rate * dur
    assert all(lo <= end <= hi + PERIOD_MS and 1 <= len(d) <= max_bytes for end, d in garbage)
    assert sitl.server.fault_counters()["up_garbage"] == rate * dur
    assert junk >= rate * dur                        # every random datagram had a reject
    assert len(set(stamps(c.received("ATTITUDE"), lo, hi))) == dur * 100   # telemetry intact
    assert {ts for ts, _ in c.ts_replies} >= set(c.ts_sent[:-2])            # still answering


def test_cut_silences_both_ways_and_the_clock_keeps_going(faulty):
    """3 s cut: nothing from the SITL but the lockstep terminators, nothing reaches the
    vehicle (no TIMESYNC answered, setpoints lost: offboard-loss failsafe after COM_OF_LOSS_T
    in simulated time), yet the run stays locked (one period per setpoint)."""
    start, dur = 1.0, 3.0
    sitl, c, _ = faulty([{"kind": "cut", "start_s": start, "duration_s": dur}])
    ref = takeoff_to_offboard(c, ("attitude", (1.0, 0.0, 0.0, 0.0), HOVER_THRUST))
    c.timesync = True
    c.run_until_ms(ref + int((start + dur + 1.0) * 1000))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    # sent during the cut: a stamp in [lo, hi), or anything in a batch that ends inside it
    # (the batch ending at lo + 20 holds what was sent in (lo, lo + 20])
    inside = [m for end, dgrams in c.batch_log() for _, ms in dgrams for m in ms
              if m.get_type() != "STATUSTEXT"            # the fault announcement passes
              and (lo <= getattr(m, "time_boot_ms", -1) < hi or lo + PERIOD_MS <= end < hi)]
    assert any(m.time_boot_ms == hi for m in c.received("ATTITUDE"))     # back at the end
    asked = [t for t in c.ts_sent if up_window(t, lo, hi)]      # reached the SITL in the cut
    answered = {ts for ts, _ in c.ts_replies}
    print(f"\ncut 3 s: {len(inside)} messages through, {sum(t in answered for t in asked)} of "
          f"{len(asked)} TIMESYNC answered; mode after {c.mode == custom_mode_of('AUTO.LOITER')}")
    assert inside == []
    assert not any(t in answered for t in asked)
    assert all(t in answered for t in c.ts_sent
               if not up_window(t, lo, hi) and t < c.ts_sent[-2])    # (the last: not yet)
    assert c.mode == custom_mode_of("AUTO.LOITER")     # the failsafe happened during the cut
    ends = [t for t, _ in c.batch_log() if lo <= t < hi]
    assert {b - a for a, b in zip(ends, ends[1:])} == {PERIOD_MS}
    assert sitl.server.drop_counters()["lockstep_timeouts"] == 0
    fs = [t for sev, t, _ in c.texts if "offboard lost" in t]
    assert not fs                                     # said during the cut: lost with it


# ------------------------------------------------------------------------------ sensor faults
@pytest.mark.parametrize("gps_fix_type", [3, 1])
def test_rtk_dropout_withholds_position_for_exactly_the_duration(faulty, gps_fix_type):
    """2 s without LOCAL_POSITION_NED / GLOBAL_POSITION_INT (also on request) while ATTITUDE
    goes on. GPS_RAW_INT goes on too: by default (fix type 3) with a standalone fix, current
    but noisier (what flightctl's ride-through takes its velocity from); with fix type 1
    with no fix: frozen, velocity unknown."""
    start, dur = 1.0, 2.0
    sitl, c, _ = faulty([{"kind": "rtk_dropout", "start_s": start, "duration_s": dur,
                          **({} if gps_fix_type == 3 else {"gps_fix_type": gps_fix_type})}])
    ref = takeoff_to_offboard(c, ("velocity", (1.0, 0.0, 0.0), 0.0))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    c.run_until_ms(int(lo) + 500)
    assert c.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == \
        MAV.MAV_RESULT_TEMPORARILY_REJECTED           # no valid solution to send on request
    c.run_until_ms(ref + int((start + dur + 1.0) * 1000))
    assert c.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == \
        MAV.MAV_RESULT_ACCEPTED
    ev = fault_events(sitl)
    assert [(e["event"], e["t_s"] * 1000) for e in ev] == [("start", lo), ("end", hi)]
    lpn = [m.time_boot_ms for m in c.received("LOCAL_POSITION_NED")]
    gpi = [m.time_boot_ms for m in c.received("GLOBAL_POSITION_INT")]
    att = [m.time_boot_ms for m in c.received("ATTITUDE")]
    for name, ts, period in (("LOCAL_POSITION_NED", lpn, 1000 / 30), ("GLOBAL_POSITION_INT",
                                                                       gpi, 20)):
        last_before = max(t for t in ts if t < lo)
        first_after = min(t for t in ts if t >= lo)
        print(f"\n{name}: last {lo - last_before:.0f} ms before the start, next "
              f"{first_after - hi:.0f} ms after the end (period {period:.1f} ms)")
        assert first_after >= hi and first_after - hi < period + 1
        assert lo - last_before <= period + 1
    assert len(stamps(c.received("ATTITUDE"), lo, hi)) == dur * 100      # continues
    assert len(att) == len(set(att))
    # GPS_RAW_INT is stamped with its (0.2 s delayed) sample time: pick it by batch instead
    gps = [(end, m) for end, dgrams in c.batch_log() for _, ms in dgrams for m in ms
           if m.get_type() == "GPS_RAW_INT"]
    during = [m for end, m in gps if lo < end <= hi]
    normal = [m for end, m in gps if end <= lo or end > hi]
    assert len(during) == dur * 10                    # 10 Hz, still sent
    assert all(m.fix_type == 6 for m in normal)       # RTK fixed before and after
    if gps_fix_type == 3:
        speeds = [m.vel / 100.0 for m in during]
        print(f"standalone fix: eph {during[0].eph} cm, {during[0].satellites_visible} sats, "
              f"ground speed {statistics.mean(speeds):.2f} m/s (+-{statistics.pstdev(speeds):.2f})"
              f" flying 1 m/s north")
        assert all(m.fix_type == 3 and m.satellites_visible == 9 and m.eph == 100
                   and m.h_acc == 1000 for m in during)
        assert len({m.time_usec for m in during}) == len(during)         # a new fix each time
        assert statistics.mean(speeds) == pytest.approx(1.0, abs=0.1)    # 4 sigma of 20: 0.09
        assert during[-1].lat > during[0].lat          # flying north: the fix moves
    else:
        assert all(m.fix_type == 1 and m.satellites_visible == 0 and m.eph == 65535
                   and m.vel == 65535 for m in during)
        assert len({(m.lat, m.lon, m.time_usec) for m in during}) == 1     # no new fix
        after = [m for end, m in gps if end > hi]
        assert after[-1].lat > during[0].lat


def test_rtk_jump_offsets_position_and_velocity(faulty):
    """In OFFBOARD attitude hover (the onboard position loop idle) the reported solution
    steps by the offsets at the start and back at the end."""
    jump = {"north_m": 3.0, "east_m": -2.0, "vn_mps": 0.5, "ve_mps": -0.25}
    start, dur = 1.0, 2.0
    sitl, c, _ = faulty([{"kind": "rtk_jump", "start_s": start, "duration_s": dur, **jump}])
    ref = takeoff_to_offboard(c, ("attitude", (1.0, 0.0, 0.0, 0.0), HOVER_THRUST))
    truth = []                                        # the true position at every batch
    c.run_until_ms(ref + int((start + dur + 0.5) * 1000),
                   on_step=lambda c: truth.append(tuple(sitl.server.v.state.pos_ned_m)))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    lpn = sorted(c.received("LOCAL_POSITION_NED"), key=lambda m: m.time_boot_ms)

    def step_at(t_ms):
        a = max((m for m in lpn if m.time_boot_ms < t_ms), key=lambda m: m.time_boot_ms)
        b = min((m for m in lpn if m.time_boot_ms >= t_ms), key=lambda m: m.time_boot_ms)
        return b.x - a.x, b.y - a.y, b.vx - a.vx, b.vy - a.vy

    on, off = step_at(lo), step_at(hi)
    print(f"\nrtk_jump (3, -2) m (0.5, -0.25) m/s: on {tuple(round(x, 3) for x in on)}, "
          f"off {tuple(round(x, 3) for x in off)}")
    want = (jump["north_m"], jump["east_m"], jump["vn_mps"], jump["ve_mps"])
    # one 33 ms sample apart: RTK noise 0.01 m / 0.02 m/s per sample (4 sigma of the
    # difference: 0.06 / 0.12) and the hover's own drift
    for got, w, tol in zip(on, want, (0.06, 0.06, 0.12, 0.12)):
        assert got == pytest.approx(w, abs=tol)
    for got, w, tol in zip(off, want, (0.06, 0.06, 0.12, 0.12)):
        assert got == pytest.approx(-w, abs=tol)
    gpi = sorted(c.received("GLOBAL_POSITION_INT"), key=lambda m: m.time_boot_ms)
    a = max((m for m in gpi if m.time_boot_ms < lo), key=lambda m: m.time_boot_ms)
    b = min((m for m in gpi if m.time_boot_ms >= lo), key=lambda m: m.time_boot_ms)
    dlat_1e7 = math.degrees(jump["north_m"] / 6378137.0) * 1e7
    assert b.lat - a.lat == pytest.approx(dlat_1e7, abs=10)       # 1e-6 deg = 0.11 m
    # the vehicle itself did not jump: the offset is in the estimate only (< 1 cm / batch)
    assert max(math.dist(p, q) for p, q in zip(truth, truth[1:])) < 0.05


def test_attitude_bias_shifts_the_reported_attitude_at_hover(faulty):
    """Roll 0.1, pitch -0.05 rad of estimate bias in the SITL's own velocity hold (OFFBOARD,
    zero velocity): the loop levels the *true* attitude, so the reported one settles at the
    bias (the paper's CG-offset hover roll)."""
    bias, start, dur = (0.1, -0.05), 0.5, 4.0
    sitl, c, _ = faulty([{"kind": "attitude_bias", "start_s": start, "duration_s": dur,
                          "roll_rad": bias[0], "pitch_rad": bias[1]}])
    ref = takeoff_to_offboard(c, ("velocity", (0.0, 0.0, 0.0), 0.0))
    truth = []
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    c.run_until_ms(int(hi) - 1000, on_step=None)
    c.run_until_ms(int(hi) - 20, on_step=lambda c: truth.append(sitl.server.v.euler_true_rad))
    c.run_until_ms(int(hi) + 3000)
    att = c.received("ATTITUDE")
    before = [(m.roll, m.pitch) for m in att if lo - 500 <= m.time_boot_ms < lo]
    late = [(m.roll, m.pitch) for m in att if hi - 1500 <= m.time_boot_ms < hi]
    after = [(m.roll, m.pitch) for m in att if hi + 2000 <= m.time_boot_ms < hi + 3000]
    mean = lambda xs, i: statistics.mean(x[i] for x in xs)          # noqa: E731
    print(f"\nattitude_bias (0.1, -0.05): reported before ({mean(before, 0):+.3f}, "
          f"{mean(before, 1):+.3f}), last 1.5 s ({mean(late, 0):+.3f}, {mean(late, 1):+.3f}), "
          f"true then ({mean(truth, 0):+.3f}, {mean(truth, 1):+.3f}), 2 s after "
          f"({mean(after, 0):+.3f}, {mean(after, 1):+.3f})")
    assert abs(mean(before, 0)) < 0.02 and abs(mean(before, 1)) < 0.02
    assert mean(late, 0) == pytest.approx(bias[0], abs=0.02)
    assert mean(late, 1) == pytest.approx(bias[1], abs=0.02)
    assert abs(mean(truth, 0)) < 0.02 and abs(mean(truth, 1)) < 0.02      # vehicle level
    assert abs(mean(after, 0)) < 0.02 and abs(mean(after, 1)) < 0.02


def test_vibration_adds_attitude_estimate_noise(faulty):
    """amplitude 0.02 rad: the reported roll/pitch get white noise of that std. Measured
    as std(first differences) / sqrt(2), which the slow estimate wander and the vehicle's
    motion hardly touch (0.0002 rad without the fault)."""
    amp, start, dur = 0.02, 0.5, 3.0
    sitl, c, _ = faulty([{"kind": "vibration", "start_s": start, "duration_s": dur,
                          "amplitude_rad": amp}])
    ref = takeoff_to_offboard(c, ("velocity", (0.0, 0.0, 0.0), 0.0))
    c.run_until_ms(ref + int((start + dur + 0.5) * 1000))
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    att = sorted(c.received("ATTITUDE"), key=lambda m: m.time_boot_ms)

    def white_std(lo_ms, hi_ms, axis):
        xs = [getattr(m, axis) for m in att if lo_ms <= m.time_boot_ms < hi_ms]
        return statistics.pstdev([b - a for a, b in zip(xs, xs[1:])]) / math.sqrt(2.0)

    quiet = white_std(ref, lo, "roll")
    roll, pitch = white_std(lo, hi, "roll"), white_std(lo, hi, "pitch")
    print(f"\nvibration 0.02 rad: roll {roll:.4f}, pitch {pitch:.4f} (before {quiet:.4f})")
    # 300 samples: the std is known to ~4 % (1 sigma); 0.8..1.25 allows 5 sigma and the
    # controller's reaction to the noise
    assert 0.8 * amp <= roll <= 1.25 * amp and 0.8 * amp <= pitch <= 1.25 * amp
    assert quiet < 0.1 * amp
    assert white_std(hi + 20, hi + 500, "roll") < 0.1 * amp


# ------------------------------------------------------------------------------ vehicle faults
def test_motor_out_the_thrust_goes_and_it_hovers_on_five(faulty):
    """Rotor 1 (index 0) dead for 3 s in the SITL's own position hold (AUTO.LOITER after the
    mission start) at 5.96 kg. The mixer is not told (PX4's default): the other five carry
    it. Measured: ~0.5 m of altitude lost, metres of drift and a yaw spin (a PNPNPN hexa on
    five rotors has no yaw authority to spare; see sitl/README.md)."""
    start, dur = 1.0, 3.0
    sitl, c, _ = faulty([{"kind": "motor_out", "start_s": start, "duration_s": dur,
                          "motor": 0}])
    ref = takeoff_to_offboard(c, ("velocity", (0.0, 0.0, 0.0), 0.0))
    assert c.set_mode("AUTO.LOITER") == MAV.MAV_RESULT_ACCEPTED
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    c.run_until_ms(int(lo) - 20)
    v = sitl.server.v
    z0, p0 = v.state.pos_ned_m[2], tuple(v.state.pos_ned_m)
    thrusts, zs = [], []

    def sample(c):
        thrusts.append(tuple(v.motors.thrust_n))
        zs.append(v.state.pos_ned_m[2])
    # (the in-process state may be a batch ahead of ours: the SITL computes the next while it waits)
    c.run_until_ms(int(hi) - 20 - PERIOD_MS, on_step=sample)
    p1 = v.state.pos_ned_m
    loss = max(zs) - z0
    drift = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    print(f"\nmotor_out 0 for 3 s: altitude loss {loss:.2f} m, drift {drift:.1f} m, "
          f"yaw {math.degrees(v.euler_true_rad[2]):.0f} deg, others "
          f"{min(min(t[1:]) for t in thrusts[10:]):.1f}..{max(max(t[1:]) for t in thrusts):.1f} N")
    assert all(t[0] == 0.0 for t in thrusts[1:])
    assert all(min(t[1:]) > 0.0 for t in thrusts)
    assert loss < 0.8                                 # measured 0.47 m
    assert p1[2] < -4.0 and not v.state.on_ground
    c.run_until_ms(int(hi) + 3000)
    assert v.motors.thrust_n[0] > 5.0                 # back after the fault
    assert v.state.pos_ned_m[2] < -4.0


def test_payload_drop_and_pickup_change_the_mass_the_physics_uses(faulty):
    """10.82 kg: the payload drops at +1 s (and stays off), 2 kg is picked up at +4 s for
    3 s. SIM_MASS_KG (the physics mass), the body's mass and inertia follow, and the thrust
    the SITL's velocity hold commands (ATTITUDE_TARGET) settles at each mass's hover thrust."""
    sitl, c, _ = faulty([{"kind": "payload_drop", "start_s": 1.0},
                         {"kind": "payload_pickup", "start_s": 4.0, "duration_s": 3.0,
                          "mass_kg": 2.0}], extra_args=["--payload-at", "0"])
    ref = takeoff_to_offboard(c, ("velocity", (0.0, 0.0, 0.0), 0.0), alt_m=4.0)
    v = sitl.server.v
    cfg = v.cfg

    def mass_param():
        c.params.pop("SIM_MASS_KG", None)
        c.queue(c.mav.param_request_read_encode(1, 1, b"SIM_MASS_KG", -1))
        assert c.wait_until(lambda c: "SIM_MASS_KG" in c.params, 1.0)
        return c.params["SIM_MASS_KG"]

    assert mass_param() == pytest.approx(10.82, abs=1e-4)
    c.run_until_ms(ref + 3900)
    assert mass_param() == pytest.approx(5.96, abs=1e-4)
    assert v.body.mass_kg == cfg.body.mass_kg
    assert v.body.inertia_kg_m2 == pytest.approx(cfg.body.inertia_kg_m2)
    c.run_until_ms(ref + 6900)
    assert mass_param() == pytest.approx(7.96, abs=1e-4)
    k = 2.0 / cfg.payload.mass_kg
    assert v.body.inertia_kg_m2 == pytest.approx(
        [i + k * di for i, di in zip(cfg.body.inertia_kg_m2, cfg.payload.inertia_kg_m2)])
    c.run_until_ms(ref + 10000)
    assert mass_param() == pytest.approx(5.96, abs=1e-4)       # released after 3 s

    def thrust(a_s, b_s):
        return statistics.mean(m.thrust for m in c.received("ATTITUDE_TARGET")
                               if ref + a_s * 1000 <= m.time_boot_ms < ref + b_s * 1000)

    hover = {m: m * 9.81 / (6 * cfg.motors.max_thrust_n) for m in (10.82, 5.96, 7.96)}
    got = [thrust(0.0, 1.0), thrust(2.0, 4.0), thrust(5.0, 7.0), thrust(8.0, 10.0)]
    want = [hover[10.82], hover[5.96], hover[7.96], hover[5.96]]
    print("\npayload drop, 2 kg pickup, release: hold thrust "
          + ", ".join(f"{g:.3f} (hover {w:.3f})" for g, w in zip(got, want)))
    for g, w in zip(got, want):
        assert g == pytest.approx(w, abs=0.025)       # measured within 0.009
    assert [(e["kind"], e["event"]) for e in fault_events(sitl)] == [
        ("payload_drop", "start"), ("payload_pickup", "start"), ("payload_pickup", "end")]


def test_gust_front_steps_the_wind(faulty):
    """8 m/s from the west for 4 s: the physics wind steps to (0, 8, 0) NED and back; in
    position hold the vehicle rolls into it (negative roll holds against an eastward push)."""
    start, dur = 1.0, 4.0
    sitl, c, _ = faulty([{"kind": "gust_front", "start_s": start, "duration_s": dur,
                          "speed_mps": 8.0, "from_deg": 270.0}])
    ref = takeoff_to_offboard(c, ("velocity", (0.0, 0.0, 0.0), 0.0))
    assert c.set_mode("AUTO.LOITER") == MAV.MAV_RESULT_ACCEPTED
    lo, hi = ref + start * 1000, ref + (start + dur) * 1000
    v = sitl.server.v
    c.run_until_ms(int(lo) - 40)
    assert v.wind.wind_ned_mps == pytest.approx((0.0, 0.0, 0.0))
    c.run_until_ms(int(lo) + 40)
    assert v.wind.wind_ned_mps == pytest.approx((0.0, 8.0, 0.0), abs=1e-9)
    c.run_until_ms(int(hi) - 20)
    roll = statistics.mean(m.roll for m in c.received("ATTITUDE")
                           if hi - 1500 <= m.time_boot_ms < hi)
    c.run_until_ms(int(hi) + 40)
    assert v.wind.wind_ned_mps == pytest.approx((0.0, 0.0, 0.0))
    print(f"\ngust_front 8 m/s from 270: mean roll in the last 1.5 s {roll:+.3f} rad")
    assert roll < -0.08                               # into the wind (drag ~12 N vs 58 N)


# ------------------------------------------------------------------------------ log, texts
def test_fault_log_and_statustext_over_the_console_script(faulty, tmp_path):
    """A SitlProcess (``python -m sitl --faults F --fault-log L``): one JSON line per start
    and end, flushed as it happens, t_s = the telemetry time stamp; a STATUSTEXT "fault
    start: <kind>" / "fault end: <kind>" at severity WARNING; inf: no end."""
    faults = [{"kind": "vibration", "start_s": 0.0, "duration_s": 1.0, "amplitude_rad": 0.01},
              {"kind": "loss", "start_s": 0.5, "duration_s": 0.25, "fraction": 0.1},
              {"kind": "gust_front", "start_s": 1.0, "speed_mps": 3.0, "from_deg": 90.0}]
    sitl, c, log = faulty(faults, process=True)
    c.run_for(0.5)
    assert log.read_text() == ""                       # no OFFBOARD yet: nothing started
    ref = enter_offboard(c)
    c.run_until_ms(ref + 600)
    lines = [json.loads(x) for x in log.read_text().splitlines()]   # while it still runs
    assert [(x["kind"], x["event"]) for x in lines] == [("vibration", "start"),
                                                        ("loss", "start")]
    c.run_until_ms(ref + 1500)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    want = [("vibration", 0, "start", 0.0), ("loss", 1, "start", 0.5), ("loss", 1, "end", 0.75),
            ("vibration", 0, "end", 1.0), ("gust_front", 2, "start", 1.0)]
    print("\n" + "\n".join(json.dumps(x) for x in lines))
    assert [set(x) for x in lines] == [{"kind", "index", "event", "t_s"}] * len(want)
    assert [(x["kind"], x["index"], x["event"]) for x in lines] == [w[:3] for w in want]
    for x, w in zip(lines, want):
        assert x["t_s"] == pytest.approx((ref + w[3] * 1000) / 1000.0, abs=1e-9)
    texts = [(sev, t) for sev, t, _ in c.texts if t.startswith("fault ")]
    assert texts == [(MAV.MAV_SEVERITY_WARNING, f"fault {e}: {k}") for k, _, e, _ in want]


def test_faults_wait_for_the_first_offboard(faulty):
    """start_s counts from the first switch to OFFBOARD: without one nothing starts; later
    mode changes do not move the reference."""
    sitl, c, log = faulty([{"kind": "rtk_dropout", "start_s": 0.0, "duration_s": 0.5},
                           {"kind": "rtk_dropout", "start_s": 1.5, "duration_s": 0.5}])
    c.run_for(2.0)
    assert fault_events(sitl) == [] and sitl.server.faults.reference_s is None
    assert c.received("LOCAL_POSITION_NED")
    ref = enter_offboard(c)
    assert sitl.server.faults.reference_s == pytest.approx(ref / 1000.0)
    assert c.set_mode("AUTO.LOITER") == MAV.MAV_RESULT_ACCEPTED
    assert c.set_mode("OFFBOARD") == MAV.MAV_RESULT_ACCEPTED
    c.run_until_ms(ref + 2500)
    assert [e["t_s"] for e in fault_events(sitl)] == pytest.approx(
        [ref / 1000 + t for t in (0.0, 0.5, 1.5, 2.0)])


def test_faulted_lockstep_runs_are_reproducible_from_the_seed(tmp_path):
    """The shipped bad day twice with one seed: bit-identical telemetry and fault log."""
    def run(seed: int, name: str):
        log = tmp_path / f"{name}.jsonl"
        with SitlThread(speed="max", lockstep=True, gcs=False, seed=seed,
                        lockstep_timeout_s=2.0,
                        extra_args=["--faults", str(FAULTS_DIR / "bad-day.toml"),
                                    "--fault-log", str(log), "--payload-at", "0"]) as s, \
                Client(s.client_port) as c:
            c.wait_connected()
            ref = takeoff_to_offboard(c, ("velocity", (2.0, 0.5, 0.0), 0.0))
            c.run_until_ms(ref + 30000)
            c.streaming = False
            c.step()        # the next batch: the SITL has handled our last answer
            track = [(m.time_boot_ms, m.x, m.y, m.z) for m in c.received("LOCAL_POSITION_NED")]
        # stopped (it was waiting for an answer to that batch): its counters move no more
        assert s.server.drop_counters()["lockstep_timeouts"] == 0
        return track, log.read_text(), s.server.fault_counters()
    a, b, other = run(5, "a"), run(5, "b"), run(6, "c")
    print(f"\nbad day: {len(a[0])} positions, {len(a[1].splitlines())} log lines, {a[2]}")
    assert len(a[1].splitlines()) == 24
    assert a == b
    assert a[0] != other[0] and a[2] != other[2]


# ------------------------------------------------------------------------------ files
def test_shipped_scenarios_load_and_cover_every_kind():
    files = sorted(FAULTS_DIR.glob("*.toml"))
    kinds = set()
    for f in files:
        s = load_scenario(f)
        assert s.name == f.stem and s.description
        kinds |= s.kinds
    assert kinds == set(KINDS)
    assert len(load_scenario(FAULTS_DIR / "bad-day.toml").kinds) >= 8
    assert set(FIELDS) == set(KINDS)


def _bad(tmp_path, text: str) -> str:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(FaultFileError) as e:
        load_scenario(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("bad.toml: "), msg
    return msg


GOOD = 'name = "x"\n[[fault]]\nkind = "loss"\nstart_s = 1.0\nduration_s = 2.0\nfraction = 0.1\n'
LOSS = "start_s = 1.0\nduration_s = 2.0\nfraction = 0.1"


@pytest.mark.parametrize("block,where", [
    ('kind = "lost"\n' + LOSS, "fault[1].kind: unknown kind"),
    (LOSS, "fault[1].kind: missing"),
    ('kind = "loss"\n' + LOSS.replace("start_s = 1.0", "start_s = -1.0"), "fault[1].start_s"),
    ('kind = "loss"\n' + LOSS.replace("start_s = 1.0", "start_s = nan"), "fault[1].start_s"),
    ('kind = "loss"\n' + LOSS.replace("start_s = 1.0\n", ""), "fault[1].start_s: missing"),
    ('kind = "loss"\n' + LOSS.replace("duration_s = 2.0", "duration_s = 0.0"),
     "fault[1].duration_s"),
    ('kind = "loss"\n' + LOSS.replace("duration_s = 2.0", "duration_s = -inf"),
     "fault[1].duration_s"),
    ('kind = "loss"\n' + LOSS.replace("duration_s = 2.0", 'duration_s = "2"'),
     "fault[1].duration_s"),
    ('kind = "loss"\n' + LOSS.replace("duration_s = 2.0\n", ""),
     "fault[1].duration_s: missing"),
    ('kind = "loss"\n' + LOSS.replace("0.1", "1.5"), "fault[1].fraction: must be <= 1"),
    ('kind = "loss"\n' + LOSS.replace("0.1", "0.0"), "fault[1].fraction: must be > 0"),
    ('kind = "loss"\n' + LOSS.replace("0.1", "true"), "fault[1].fraction: must be a number"),
    ('kind = "loss"\n' + LOSS.replace("fraction = 0.1", ""), "fault[1].fraction: missing"),
    ('kind = "loss"\n' + LOSS + "\nfracton = 0.2", "fault[1].fracton: unknown field"),
    ('kind = "loss"\n' + LOSS + '\ndirection = "sideways"', "fault[1].direction"),
    ('kind = "motor_out"\nstart_s = 1\nduration_s = 1\nmotor = 6', "fault[1].motor"),
    ('kind = "motor_out"\nstart_s = 1\nduration_s = 1\nmotor = 1.5', "fault[1].motor"),
    ('kind = "motor_out"\nstart_s = 1\nduration_s = 1\nmotor = 1\nthrust_fraction = 1.1',
     "fault[1].thrust_fraction"),
    ('kind = "latency"\nstart_s = 1\nduration_s = 1\nmean_s = 0.1\njitter_s = 0.2',
     "fault[1].jitter_s"),
    ('kind = "latency"\nstart_s = 1\nduration_s = 1\nmean_s = 0', "fault[1].mean_s"),
    ('kind = "garbage"\nstart_s = 1\nduration_s = 1\nrate_hz = 10\nmax_bytes = 0',
     "fault[1].max_bytes"),
    ('kind = "garbage"\nstart_s = 1\nduration_s = 1\nmax_bytes = 10', "fault[1].rate_hz"),
    ('kind = "rtk_jump"\nstart_s = 1\nduration_s = 1\nnorth_m = 0.0',
     "fault[1]: rtk_jump needs"),
    ('kind = "rtk_jump"\nstart_s = 1\nduration_s = 1\nnorth_m = "far"', "fault[1].north_m"),
    ('kind = "attitude_bias"\nstart_s = 1\nduration_s = 1\nroll_rad = 0.9',
     "fault[1].roll_rad"),
    ('kind = "vibration"\nstart_s = 1\nduration_s = 1\namplitude_rad = -0.1',
     "fault[1].amplitude_rad"),
    ('kind = "payload_pickup"\nstart_s = 1\nmass_kg = 0', "fault[1].mass_kg"),
    ('kind = "payload_drop"\nstart_s = 1\nmass_kg = 1', "fault[1].mass_kg: unknown field"),
    ('kind = "gust_front"\nstart_s = 1\nspeed_mps = 5.0\nfrom_deg = 400',
     "fault[1].from_deg"),
    ('kind = "rtk_dropout"\nstart_s = 1\nduration_s = 1\ngps_fix_type = 9',
     "fault[1].gps_fix_type"),
])
def test_bad_fault_field_is_one_line_naming_file_index_and_field(tmp_path, block, where):
    """The second fault ([1], 0-based as in the fault log) is broken; the first is fine."""
    msg = _bad(tmp_path, GOOD + "\n[[fault]]\n" + block + "\n")
    assert msg.startswith(f"bad.toml: {where}"), msg


@pytest.mark.parametrize("text,where", [
    ('name = "x"\n', "fault: missing"),
    ('name = "x"\nfault = 3\n', "fault: must be"),
    ('name = "x"\nmission = "y"\n' + GOOD.split("\n", 1)[1], "mission: unknown key"),
    ('name = 5\n' + GOOD.split("\n", 1)[1], "name: must be"),
    ('name = "x"\n[[fault\n', "invalid TOML"),
])
def test_bad_file_structure(tmp_path, text, where):
    assert where in _bad(tmp_path, text)


def test_one_shot_kinds_default_to_inf_and_transient_ones_need_a_duration(tmp_path):
    p = write_scenario(tmp_path / "ok.toml", [{"kind": "payload_drop", "start_s": 3.0},
                                              {"kind": "cut", "start_s": 1.0,
                                               "duration_s": math.inf}])
    s = load_scenario(p)
    assert math.isinf(s.faults[0].duration_s) and math.isinf(s.faults[1].duration_s)
    assert s.faults[1]["direction"] == "both"
    with pytest.raises(FaultFileError, match=r"fault\[0\].duration_s: missing"):
        load_scenario(write_scenario(tmp_path / "x.toml", [{"kind": "cut", "start_s": 1.0}]))


def test_cli_refuses_a_bad_file_with_exit_2(tmp_path):
    bad = write_scenario(tmp_path / "bad.toml", [{"kind": "loss", "start_s": 1.0,
                                                  "duration_s": 1.0, "fraction": 2.0}])
    base = [sys.executable, "-m", "sitl", "--speed", "max", "--duration", "0.1", "--no-gcs",
            "--offboard-port", "0", "--bind", "127.0.0.1"]
    for extra, text in (
            (["--faults", str(bad)], "bad.toml: fault[0].fraction: must be <= 1"),
            (["--faults", str(tmp_path / "missing.toml")], "cannot read"),
            (["--faults", str(FAULTS_DIR / "vibration.toml"), "--fault-log",
              str(tmp_path / "no" / "such" / "dir" / "log.jsonl")], "cannot write the fault log")):
        out = subprocess.run(base + extra, capture_output=True, text=True, timeout=30)
        assert out.returncode == 2, out
        assert out.stderr.count("\n") == 1 and text in out.stderr, out.stderr
        assert "SITL ready" not in out.stdout
    ok = subprocess.run(base + ["--faults", str(FAULTS_DIR / "bad-day.toml")],
                        capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and "faults 'bad-day' (13)" in ok.stdout


@pytest.mark.parametrize("line,where", [
    ("fraction = 1" + "0" * 400, "fault[0].fraction: must be finite"),       # beyond a double
    ("fraction = 0x" + "f" * 4000, "fault[0].fraction: must be finite"),
    ("fraction = 1" + "0" * 5000, "invalid TOML"),              # past Python's 4300 digits
    ("fraction = " + "[" * 2000, "invalid TOML"),                # nested too deeply
    ('fraction = "' + "x" * 5000 + '"', "fault[0].fraction: must be a number"),
])
def test_hostile_values_are_one_line_errors(tmp_path, line, where):
    text = 'name = "x"\n[[fault]]\nkind = "loss"\nstart_s = 1.0\nduration_s = 1.0\n' + line + "\n"
    msg = _bad(tmp_path, text)
    assert where in msg and len(msg) < 300, msg[:300]


def test_a_binary_file_is_refused(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(FaultFileError, match="not UTF-8"):
        load_scenario(p)


_values = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(-10**400, 10**400),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.lists(st.integers(), max_size=3), st.sampled_from(list(KINDS)),
                    st.sampled_from(["both", "up", "down"]))
_keys = st.sampled_from(sorted({k for f in FIELDS.values() for k in f}
                               | {"kind", "start_s", "duration_s", "bogus"}))


@settings(max_examples=300, deadline=None)
@given(doc=st.fixed_dictionaries({"name": _values}, optional={
    "description": _values,
    "fault": st.one_of(_values, st.lists(st.dictionaries(_keys, _values, max_size=8),
                                         max_size=3))}))
def test_any_document_loads_or_is_refused_cleanly(doc):
    from sitl.faults.scenario import scenario_from_dict
    doc = {k: v for k, v in doc.items() if v is not None}
    try:
        s = scenario_from_dict(doc, "fuzz.toml")
    except FaultFileError as e:
        assert "\n" not in str(e) and str(e).startswith("fuzz.toml: ")
    else:
        for f in s.faults:
            assert f.start_s >= 0 and f.duration_s > 0 and f.kind in KINDS
