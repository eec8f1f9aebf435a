"""The SITL server: an :class:`~sitl.autopilot.commander.Autopilot` behind PX4-style MAVLink UDP links.

One thread, one loop (``SitlServer.run``): read every link without blocking, handle messages,
advance simulated time, emit the telemetry streams that fell due, pace against the wall clock.

Time: all MAVLink time stamps are simulated time (``time_boot_ms = t_sim``). Pacing is either
``speed`` x real time (a float; ``math.inf`` = as fast as possible) or lockstep (see
sitl/README.md): once a peer streams setpoints, the server advances ``lockstep_period_s``,
sends that step's telemetry followed by a SYSTEM_TIME marker, and waits for the next setpoint
(and, at a finite ``speed``, for the step's time at that speed); after ``lockstep_timeout_s``
of wall time without one it free-runs at ``speed`` until setpoints resume. At full speed it
computes the next step while it waits, as far as the answer cannot matter, and holds what that
sends until the answer comes (:meth:`SitlServer._step_ahead`).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import Counter

from .autopilot.commander import Autopilot, mode_of_main_sub
from .faults.injector import FaultInjector
from .faults.link_faults import LinkFaults
from .faults.scenario import FaultFileError, Scenario, load_scenario
from .mavlink import codec
from .mavlink.codec import MAV
from .mavlink.commands import CommandHandler
from .mavlink.link import UdpLink, wait_readable
from .mavlink.signing import SigningConfig
from .mavlink.telemetry import (GCS_RATES_HZ, MSG_IDS, NAMES_BY_ID, ONBOARD_RATES_HZ,  # noqa: F401
                        SENSOR_BITS, StreamScheduler, TelemetryEncoder)
from .options import SitlOptions, build_autopilot
from .physics import quat

__all__ = ["SitlOptions", "SitlServer", "build_autopilot"]

COMPONENT_ID = 1
# signing link ids (the signature's stream id): one per link, so a receiver sees the vehicle's
# two links as two signing streams, each with its own strictly increasing timestamps
OFFBOARD_LINK_ID = 0
GCS_LINK_ID = 1
FREE_RUN_CHUNK_S = 0.01
LOCKSTEP_RESEND_S = 0.05         # wall: repeat the batch terminator while waiting for a reply

DROP_COUNTERS = ("rx_bad_crc", "rx_garbage", "rx_oversize", "rx_nan", "rx_wrong_target",
                 "rx_bad_setpoint", "rx_unsupported", "rx_handler_error", "rx_unsigned",
                 "rx_bad_signature")

# short labels for the 50-character STATUSTEXT report ("rx drop crc=1 junk=3 ...")
DROP_LABELS = {"rx_bad_crc": "crc", "rx_garbage": "junk", "rx_oversize": "big", "rx_nan": "nan",
               "rx_wrong_target": "tgt", "rx_bad_setpoint": "badsp", "rx_unsupported": "unsup",
               "rx_handler_error": "err", "rx_unsigned": "unsig", "rx_bad_signature": "badsig"}


class WallPace:
    """Simulated time against the wall: ``speed`` x real time (``math.inf``: no pacing).

    Anchored at one (wall, simulated) pair; a run more than :attr:`MAX_SLIP_S` off that
    schedule (held up by a slow client, or paused) is re-anchored where it is, so it never
    catches up in a burst.
    """

    MAX_SLIP_S = 0.5

    def __init__(self, speed: float, sim_s: float):
        self.speed = speed
        self.anchor(sim_s)

    def anchor(self, sim_s: float) -> None:
        self._wall_s, self._sim_s = time.monotonic(), sim_s

    def deadline(self, sim_s: float, step_s: float) -> float:
        """The monotonic wall time at which simulated time may advance from ``sim_s`` by ``step_s``."""
        if math.isinf(self.speed):
            return -math.inf
        now = time.monotonic()
        deadline = self._wall_s + (sim_s + step_s - self._sim_s) / self.speed
        if abs(deadline - now) > self.MAX_SLIP_S:
            self._wall_s, self._sim_s = now, sim_s
            deadline = now + step_s / self.speed
        return deadline


class SitlServer:
    """The loop around one :class:`~sitl.autopilot.commander.Autopilot`: links, pacing, lockstep.

    Telemetry scheduling and encoding live in :mod:`sitl.mavlink.telemetry`, commands and parameters
    in :mod:`sitl.mavlink.commands`; this class reads the links, dispatches, advances simulated time
    and paces it (free run at ``speed`` or lockstep).
    """

    def __init__(self, opts: SitlOptions, autopilot: Autopilot | None = None):
        self.opts = opts
        # the key and the fault file first: a bad file must fail before any port is bound
        self.signing = (SigningConfig.from_file(opts.signing_key_file)
                        if opts.signing_key_file else None)
        self.scenario = load_scenario(opts.faults_file) if opts.faults_file else None
        self.ap = autopilot or build_autopilot(opts)
        fault_log = None
        if opts.fault_log_file:
            try:
                fault_log = open(opts.fault_log_file, "w", encoding="utf-8")
            except OSError as e:
                raise FaultFileError(f"{opts.fault_log_file}: cannot write the fault log: "
                                     f"{e.strerror}") from None
        self.setpoint_log = None
        if opts.setpoint_log_file:
            try:
                self.setpoint_log = open(opts.setpoint_log_file, "w", encoding="utf-8", buffering=1)
            except OSError as e:
                raise FaultFileError(f"{opts.setpoint_log_file}: cannot write the setpoint log: "
                                     f"{e.strerror}") from None
        self.v = self.ap.vehicle
        self.system_id = opts.instance + 1
        ports = opts.ports()
        self.links: list[UdpLink] = []
        self.scheduler = StreamScheduler()
        self.offboard = UdpLink("offboard", opts.bind_host, ports["offboard_local"],
                                (opts.remote_host, ports["offboard_remote"]), self.system_id,
                                signing=self.signing, link_id=OFFBOARD_LINK_ID)
        self.links.append(self.offboard)
        self.scheduler.add_link(self.offboard, ONBOARD_RATES_HZ)
        self.gcs: UdpLink | None = None
        if ports["gcs_remote"] is not None:
            self.gcs = UdpLink("gcs", opts.bind_host, ports["gcs_local"],
                               (opts.remote_host, ports["gcs_remote"]), self.system_id,
                               signing=self.signing, link_id=GCS_LINK_ID)
            self.links.append(self.gcs)
            self.scheduler.add_link(self.gcs, GCS_RATES_HZ)
        self.streams = self.scheduler.streams       # link -> {name: Stream}
        self.telemetry = TelemetryEncoder(self.ap, self.system_id)
        self.counters: Counter = Counter()
        self.commands = CommandHandler(self.ap, self.telemetry, self.scheduler, self.counters,
                                       self._statustext)
        self.faults: FaultInjector | None = None
        self.link_faults: LinkFaults | None = None
        if self.scenario is not None or fault_log is not None:
            self._setup_faults(fault_log)
        self.stop_event = threading.Event()
        self.ready_event = threading.Event()
        self._msg_cursor = 0
        self._drops_reported = 0
        self._drops_report_t = -1e9
        self.lockstep_engaged = False
        self._lockstep_released = False  # the companion said it is going away: free-run without waiting
        self._sp_since_step = False
        self._batch_ms = -1_000_000           # time_boot_ms of the last lockstep batch
        self._batch_end: dict[UdpLink, bytes] = {}   # the last batch's terminator, per link (resends)
        # a batch computed ahead (_step_ahead): its steps left after the held commander tick (-1: it
        # had none, all of it is done); None: nothing ahead
        self._ahead: int | None = None
        self._sp_seen_count = 0
        self.wall_start = time.monotonic()
        self.last_handler_error = ""

    # ------------------------------------------------------------------ public API
    def drop_counters(self) -> dict[str, int]:
        """Malformed/hostile input counters, summed over links and the message handlers."""
        total: Counter = Counter()
        for link in self.links:
            total.update(link.counters)
        total.update(self.counters)
        return {k: int(total[k]) for k in (*DROP_COUNTERS, "rx_messages", "rx_datagrams",
                                           "tx_packets", "lockstep_steps", "lockstep_timeouts",
                                           "lockstep_releases", "lockstep_stale", "lockstep_resends")}

    def stop(self) -> None:
        self.stop_event.set()

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self.faults is not None:
            self.faults.close()
        if self.setpoint_log is not None:
            self.setpoint_log.close()

    def fault_counters(self) -> dict[str, int]:
        """What the link faults did, e.g. down_loss_dropped, up_latency_delayed."""
        return dict(self.link_faults.counters) if self.link_faults is not None else {}

    def _faults_banner(self) -> str:
        sc = self.scenario
        return f", faults {sc.name!r} ({len(sc.faults)})" if sc is not None else ""

    def _setup_faults(self, fault_log) -> None:
        """Fault injection (sitl/faults/injector.py); link faults only on the offboard link."""
        scenario = self.scenario
        if scenario is not None and any(f.is_link for f in scenario.faults):
            off = self.offboard

            def deliver_up(msgs: list, addr: tuple) -> None:
                for m in msgs:
                    self._dispatch(off, m, addr, paced=False)

            def inject_up(data: bytes) -> None:      # garbage toward the vehicle
                addr = off.last_rx_addr or ("0.0.0.0", 0)
                deliver_up(off.parse(data, addr), addr)

            self.link_faults = LinkFaults(self.opts.seed, lambda: self.v.t_s, off.send_past_faults,
                                          deliver_up, inject_up)
            off.faults = self.link_faults
        if scenario is None:                      # a fault log alone: it stays empty
            scenario = Scenario("none", "", ())
        self.faults = FaultInjector(scenario, self.ap, self.telemetry, self.opts.seed,
                                    lambda sev, text: self._statustext(sev, text, True),
                                    self._boot_ms, self.link_faults, fault_log)

    @property
    def t_s(self) -> float:
        return self.v.t_s

    def encode(self, mav, name: str) -> bytes | None:
        """Encode one telemetry message from the current simulated state (advances seq)."""
        return self.telemetry.encode(mav, name)

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        """Serve until stop() or duration_s of simulated time; always closes the sockets."""
        try:
            self._run()
        finally:
            self.close()

    def _run(self) -> None:
        o = self.opts
        speed = o.speed if o.speed > 0 else math.inf
        pace = WallPace(speed, self.t_s)
        self._emit_due()
        self.ready_event.set()
        if o.announce:           # the start-up handshake SitlProcess waits for (even if quiet)
            p = o.ports()
            print(f"SITL ready: sysid {self.system_id}, offboard udp {self.offboard.local_port}"
                  f" -> {p['offboard_remote']}, gcs "
                  f"{self.gcs.local_port if self.gcs else '-'} -> {p['gcs_remote']}, "
                  f"speed {'max' if math.isinf(speed) else speed}, "
                  f"lockstep {'on' if o.lockstep else 'off'}"
                  f"{', signing required' if self.signing else ''}"
                  f"{self._faults_banner()}", flush=True)
        wait_started = time.monotonic()
        starting = False
        if o.lockstep:
            # locked from t = 0: a client that answers from the first batch gets a run that
            # depends only on the seed and its own setpoints (reproducible)
            self.lockstep_engaged = starting = True
            self._end_batch()
        last_resend = wait_started
        while not self.stop_event.is_set():
            if o.duration_s is not None and self.t_s >= o.duration_s - 1e-9:
                break
            self._service()
            if o.lockstep and self.lockstep_engaged:
                if self._sp_since_step:
                    left = pace.deadline(self.t_s, o.lockstep_period_s) - time.monotonic()
                    if left > 0.0:  # locked, and no faster than --speed (PX4's lockstep with a speed factor)
                        wait_readable(self.links, left)
                        continue
                    self._sp_since_step = False
                    starting = False
                    if self._ahead is not None:
                        self._finish_ahead(release=False)    # (the terminator joins what was held)
                    else:
                        self._advance(o.lockstep_period_s)
                    self._end_batch()
                    self.counters["lockstep_steps"] += 1
                    wait_started = last_resend = time.monotonic()
                    if math.isinf(speed) and (o.duration_s is None
                                              or self.t_s + o.lockstep_period_s < o.duration_s - 1e-9):
                        self._step_ahead(o.lockstep_period_s)
                    continue
                if self._lockstep_released:
                    # the stepping companion ended (its last HEARTBEAT): free-run now, not after the timeout
                    self._finish_ahead()
                    self._lockstep_released = self.lockstep_engaged = starting = False
                    self.counters["lockstep_releases"] += 1
                    pace.anchor(self.t_s)
                    continue
                now = time.monotonic()
                limit = o.lockstep_start_timeout_s if starting else o.lockstep_timeout_s
                remaining = wait_started + limit - now
                if remaining <= 0.0:
                    # dead or slow client: free-run so sim-time failsafes still happen
                    self._finish_ahead()
                    self.lockstep_engaged = starting = False
                    self.counters["lockstep_timeouts"] += 1
                    pace.anchor(self.t_s)
                    continue
                if now - last_resend >= LOCKSTEP_RESEND_S:
                    # the batch terminator (or the reply) may have been lost: say it again;
                    # a duplicate reply is stale and does not release a second step
                    last_resend = now
                    self._resend_batch_end(with_heartbeat=starting)
                    self.counters["lockstep_resends"] += 1
                # the answer usually comes within microseconds: poll for it (a while after the batch),
                # then sleep
                wait_readable(self.links, min(remaining, LOCKSTEP_RESEND_S),
                              poll_s=max(0.0, wait_started + o.lockstep_spin_s - now))
                continue
            # free run at `speed`
            if o.lockstep and self._sp_since_step:
                self.lockstep_engaged = True       # setpoints (re)appeared: lock on
                continue
            if not math.isinf(speed):
                deadline = pace.deadline(self.t_s, FREE_RUN_CHUNK_S)
                while not self.stop_event.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        break
                    if wait_readable(self.links, left):
                        self._service()
                        if o.lockstep and self._sp_since_step:
                            break
                if o.lockstep and self._sp_since_step:
                    continue
            self._advance(FREE_RUN_CHUNK_S)

    def _advance(self, duration_s: float) -> None:
        """Step the autopilot for duration_s of simulated time, emitting streams on time."""
        self._steps(int(round(duration_s / self.v.dt_s)))

    def _steps(self, n: int, ahead: bool = False) -> None:
        """n physics steps with their commander ticks, each followed by the fault tick and the streams
        that fell due. ``ahead``: stop at the first commander tick that falls due (after its step's
        physics) and leave it, with the rest, to :meth:`_finish_ahead`."""
        ap = self.ap
        for i in range(n):
            if ap.step_vehicle():
                if ahead:
                    # the faults' events of this instant before any input of it, as on every
                    # other step (their tick after the commander's comes again when it runs)
                    if self.faults is not None:
                        self.faults.tick(self.v.t_s)
                    self._ahead = n - i - 1
                    return
                ap.update()
            self._after_step()
        if ahead:
            self._ahead = -1
            return
        self._flush_statustext()
        self._report_drops()

    def _after_step(self) -> None:
        """What follows a physics step and its commander tick: the faults' tick, the streams that fell due."""
        if self.faults is not None:
            self.faults.tick(self.v.t_s)
        if self.v.t_s + 1e-9 >= self.scheduler.next_due_s:
            self._emit_due()

    def _step_ahead(self, duration_s: float) -> None:
        """Lockstep at full speed: compute the next batch while the client answers this one, as far as
        its answer cannot matter. Only the commander's tick applies an offboard setpoint, so the batch
        runs up to the physics of the first step whose commander tick falls due (in a batch of one
        commander period, the last step). Everything the links would send meanwhile is held
        (:meth:`UdpLink.hold`): the client must not see the next batch before it has answered this one.
        Input that comes in the wait is handled at that held tick's time, just before the tick: what a
        client sends in answer to batch k acts at the end of batch k + 1 either way."""
        for link in self.links:
            link.hold()
        self._steps(int(round(duration_s / self.v.dt_s)), ahead=True)

    def _finish_ahead(self, release: bool = True) -> None:
        """The batch computed ahead, completed: the held commander tick (with what came in the wait),
        its step's fault tick and streams, the batch's remaining steps; then what was held leaves
        (``release`` False: with the batch's terminator, :meth:`_end_batch`)."""
        if self._ahead is None:
            return
        rest, self._ahead = self._ahead, None
        if rest >= 0:
            self.ap.update()
            self._after_step()
            self._steps(rest)
        else:
            self._flush_statustext()
            self._report_drops()
        if release:
            for link in self.links:
                link.release()

    def _end_batch(self, with_heartbeat: bool = False) -> None:
        """Lockstep batch terminator: SYSTEM_TIME with time_boot_ms = the step's end, never delayed
        or dropped by a link fault (sitl/faults/link_faults.py); a datagram of its own but after a
        batch computed ahead, where it ends the held frames' datagram (faults or not, it comes last)."""
        self._batch_ms = self._boot_ms()
        for link in self.links:
            if with_heartbeat:         # waiting at t = 0: let a late client discover us
                link.send(self.encode(link.mav, "HEARTBEAT"), bypass_faults=True)
            frame = codec.FAST_SYSTEM_TIME.pack(link.mav, 0, self._batch_ms)
            self._batch_end[link] = frame
            link.send(frame, bypass_faults=True)
            # after a batch computed ahead: what was held, the terminator last (without link faults
            # in the same datagram: one system call, one wake of the client, one parse)
            link.release()

    def _resend_batch_end(self, with_heartbeat: bool = False) -> None:
        """The last batch's terminator again (it or its answer may have been lost). With the next batch
        computed ahead, the very same frame, past what is held (the held frames come after it)."""
        if self._ahead is None:
            self._end_batch(with_heartbeat)
            return
        for link in self.links:
            frame = self._batch_end.get(link)
            if frame is not None:
                link.send_now(frame, past_hold=True)

    def _service(self) -> None:
        for link in self.links:
            if link.faults is None:
                for msg, addr in link.poll():
                    self._dispatch(link, msg, addr)
                continue
            for msgs, addr in link.poll_datagrams():
                # lockstep pacing on arrival, then the datagram's contents through the faults
                for m in msgs:
                    self._pace_on_arrival(m)
                link.faults.up(msgs, addr)
        if self.faults is not None:
            self.faults.tick(self.v.t_s)        # a switch to OFFBOARD starts the clock

    def _dispatch(self, link: UdpLink, msg, addr: tuple, paced: bool = True) -> None:
        try:
            self._handle(link, msg, addr, paced)
        except Exception as e:          # never let input crash the simulation
            self.counters["rx_handler_error"] += 1
            self.last_handler_error = f"{msg.get_type()}: {e!r}"
            if not self.opts.quiet:
                print(f"SITL: handler error on {msg.get_type()}: {e!r}", file=sys.stderr)

    # ------------------------------------------------------------------ telemetry
    def _boot_ms(self) -> int:
        return self.telemetry.boot_ms()

    def _emit_due(self) -> None:
        """Send every stream whose sim-time deadline has passed (they share a datagram)."""
        for link, name in self.scheduler.pop_due(self.t_s):
            self._send_stream(link, name)
        for link in self.links:
            # each physics step's frames leave at once: the client parses them on its core while
            # this one computes the rest of the lockstep step (bundling a whole step in one
            # datagram with its terminator cost that overlap: 22 -> 18x closed loop)
            link.flush()

    def _send_stream(self, link: UdpLink, name: str) -> None:
        if name == "SYSTEM_TIME" and self.lockstep_engaged:
            return          # in lockstep the batch terminator is the only SYSTEM_TIME
        data = self.telemetry.encode(link.mav, name)
        if data is not None:
            link.queue(data)

    def _flush_statustext(self) -> None:
        msgs = self.ap.messages
        while self._msg_cursor < len(msgs):
            sev, text = msgs[self._msg_cursor]
            self._msg_cursor += 1
            self._statustext(sev, text)
        if self._msg_cursor > 10:            # keep the commander's list short
            del msgs[:self._msg_cursor]
            self._msg_cursor = 0

    def _statustext(self, severity: int, text: str, bypass_faults: bool = False) -> None:
        for link in self.links:
            link.send_msg(link.mav.statustext_encode(severity, text.encode()[:50]),
                          bypass_faults)

    def _report_drops(self) -> None:
        """STATUSTEXT with the drop counters when they change (at most once per sim second)."""
        if self.t_s - self._drops_report_t < 1.0:
            return
        self._drops_report_t = self.t_s
        d = self.drop_counters()
        total = sum(d[k] for k in DROP_COUNTERS)
        if total != self._drops_reported:
            self._drops_reported = total
            short = " ".join(f"{DROP_LABELS[k]}={d[k]}" for k in DROP_COUNTERS if d[k])
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"rx drop {short}"[:50])

    # ------------------------------------------------------------------ input
    def _handle(self, link: UdpLink, msg, addr: tuple, paced: bool = True) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            # a GCS or a companion (on a vehicle, the companion shares our system id: component 191)
            if (msg.get_srcSystem(), msg.get_srcComponent()) != (self.system_id, COMPONENT_ID):
                self.ap.peer_heartbeat()
            if link is self.offboard and msg.system_status == MAV.MAV_STATE_POWEROFF and self.lockstep_engaged:
                self._lockstep_released = True  # (setpoints that come after it lock on again)
            return
        if t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG",
                 "COMMAND_INT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
                 "SET_MODE", "LOG_REQUEST_LIST"):
            if not codec.target_matches(msg, self.system_id, COMPONENT_ID):
                self.counters["rx_wrong_target"] += 1
                return
        if t == "SET_ATTITUDE_TARGET":
            self._on_setpoint(msg, lambda: codec.decode_attitude_target(
                msg, self.v.q_sp, self.v.thrust_sp_norm), paced)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, lambda: codec.decode_position_target(
                msg, self.v.euler_est_rad[2]), paced)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.on_command(link, msg, addr)
        elif t == "PARAM_REQUEST_LIST":
            self.commands.on_param_request_list(link, msg, addr)
        elif t == "PARAM_REQUEST_READ":
            self.commands.on_param_read(link, msg, addr)
        elif t == "PARAM_SET":
            self.commands.on_param_set(link, msg, addr)
        elif t == "LOG_REQUEST_LIST":
            self.commands.on_log_request_list(link, msg, addr)
        elif t == "SET_MODE":
            mode = mode_of_main_sub((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            if mode is not None:
                self.ap.set_mode(mode)
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                link.send_msg_to(link.mav.timesync_encode(int(self.t_s * 1e9), msg.ts1), addr)
                if paced and link is self.offboard:
                    self._release_step(_timesync_stamp_ms(msg))
        else:
            self.counters["rx_ignored"] += 1

    def _on_setpoint(self, msg, decode, paced: bool = True) -> None:
        try:
            sp = decode()
        except codec.SetpointError as e:
            self.counters[e.counter] += 1
            return
        if self.setpoint_log is not None:
            self._log_setpoint(msg, sp)
        self.ap.offboard_setpoint(sp)
        if paced:
            self._release_step(msg.time_boot_ms)

    def _log_setpoint(self, msg, sp: tuple) -> None:
        """One JSON line per setpoint received: what the vehicle was told, and in which mode."""
        entry = {"t_s": round(self.t_s, 4), "kind": sp[0], "mode": self.ap.mode, "armed": self.ap.armed,
                 "src": [msg.get_srcSystem(), msg.get_srcComponent()]}
        if sp[0] == "attitude":
            roll, pitch, yaw = quat.to_euler(sp[1])
            entry.update(roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, thrust=sp[2])
        elif sp[0] == "velocity":
            entry["velocity_ned_mps"] = [float(x) for x in sp[1]]
        self.setpoint_log.write(json.dumps(entry) + "\n")

    def _release_step(self, stamp_ms: int) -> None:
        if self._is_stale_reply(stamp_ms):
            self.counters["lockstep_stale"] += 1     # a 2nd reply to an earlier batch
        else:
            self._sp_since_step = True

    def _pace_on_arrival(self, msg) -> None:
        """With link faults: a valid setpoint releases its lockstep step when it arrives,
        whatever the faults then do with it (sitl/faults/link_faults.py)."""
        t = msg.get_type()
        if t == "TIMESYNC" and msg.tc1 == 0:
            self._release_step(_timesync_stamp_ms(msg))
            return
        if t not in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
            return
        if not codec.target_matches(msg, self.system_id, COMPONENT_ID):
            return
        try:
            if t == "SET_ATTITUDE_TARGET":
                codec.decode_attitude_target(msg, self.v.q_sp, self.v.thrust_sp_norm)
            else:
                codec.decode_position_target(msg, self.v.euler_est_rad[2])
        except (codec.SetpointError, TypeError, ValueError):
            return
        self._release_step(msg.time_boot_ms)

    def _is_stale_reply(self, stamp_ms: int) -> bool:
        """Lockstep: a setpoint stamped with an earlier batch's time does not release a step.

        A client answering every batch echoes its SYSTEM_TIME time_boot_ms; extra replies to
        a batch (e.g. one per ATTITUDE) then arrive stamped with an older batch time and must
        not advance time a second time. Stamp 0 (or any other clock) always releases.
        """
        if not self.lockstep_engaged or stamp_ms == 0:
            return False
        period_ms = self.opts.lockstep_period_s * 1000.0
        # an older batch is at least one period back; half a period of slack absorbs clients
        # that truncate (int(4.18 * 1000) == 4179)
        return self._batch_ms - 3.0 * period_ms <= stamp_ms <= self._batch_ms - 0.5 * period_ms


def _timesync_stamp_ms(msg) -> int:
    """A TIMESYNC request's ``ts1`` (ns) as a lockstep stamp (ms): a client stamps it with the batch."""
    return round(msg.ts1 / 1e6) if 0 <= msg.ts1 < 2**62 else 0
