"""What ``flightctl fly`` is asked to do: one options object for the runtime's parts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from flightctl.mavlink.codec import COMPANION_COMPONENT_ID
from flightctl.runtime.flight_control import Limits
from flightctl.runtime.vertical import VerticalGains


@dataclass
class FlyOptions:
    url: str
    controller: str = "rmismc"
    takeoff_alt_m: float | None = None
    land_at_end: bool = True
    clock: str = "wall"  # wall: 50 Hz on the monotonic clock; vehicle: on time_boot_ms; lockstep: on SYSTEM_TIME
    record_dir: Path = Path("runs/fly")  # a new or empty folder (flightctl fly makes runs/<time>-fly)
    stale_s: float = 0.3  # telemetry older than this (vehicle time) -> failsafe
    stale_wall_s: float | None = None  # and no telemetry for this long (wall); default: stale_s on the
    #                                    wall clock, 1.5 s when pacing on the vehicle's clock (lockstep
    #                                    vehicles wait for us; a starved CPU is not a lost link)
    stall_s: float = 0.1
    prime_s: float = 1.0
    settle_speed_mps: float = 0.3  # hand-over waits for the autopilot's hold to be this calm for 1 s
    settle_timeout_s: float = 10.0  # ... or this long (vehicle time), whichever first
    failsafe_level_s: float = 1.0
    tilt_saturated_s: float = 3.0
    divergence_mps: float = 3.0
    divergence_s: float = 1.0
    hover_thrust: float | None = None
    velocity_source: str = "local"  # local: LOCAL_POSITION_NED (RTK), bridged on GPS_RAW_INT; gps: GPS_RAW_INT only
    rtk_bridge_s: float = 0.3  # RTK this old: predict, then take GPS_RAW_INT's velocity (runtime/velocity.py)
    rtk_loss_limit_s: float = 5.0  # RTK lost this long: level, then hand back to hold (PX4's COM_POS_FS_DELAY is 1 s)
    velocity_loss_limit_s: float = 1.0  # no velocity from any source this long: the same
    limits: Limits = field(default_factory=Limits)
    connect_timeout_s: float = 30.0
    arm_timeout_s: float = 60.0
    offboard_timeout_s: float = 5.0
    land_timeout_s: float = 60.0
    live: bool = False
    precise_wait_s: float = 0.0015
    realtime_priority: int = 0  # >0: ask for SCHED_FIFO at this priority (needs CAP_SYS_NICE); 0: normal
    raw_tlog: bool = True
    velocity_command: bool = False  # fly the mission with PX4's own velocity controller instead
    follow_link_delay: bool = True  # carry the link's measured round trip (TIMESYNC) into RM-ISMC's predictor
    vertical: VerticalGains | None = None  # None: by the gains file's velocity lag (see UNLAGGED_VERTICAL)
    trim_streams: bool | None = None  # stop streams the runtime never reads (CPU at a speed factor > 1);
    #                                    None: only on a link no one else uses (never with gcs_url)
    engage: str = "auto"  # auto: take OFFBOARD (only with takeoff_alt_m or airborne); pilot: wait for the pilot's
    handback_stream_s: float = 3.0  # hand-back: stream level until the heartbeat leaves OFFBOARD, at most this long
    consumer_error_limit: int = 5  # exceptions in message consumers before the flight ends (INTERNAL_ERROR)
    silence_s: float | None = None  # waiting for the pilot, the vehicle silent this long ends the flight
    #                                 (serve reconnects and asks for its streams anew); None: wait on
    flow_control: str = "none"  # serial: none | rtscts
    wait_for_device: bool = False  # serial: a device not there (yet) is waited for (serve), not an error (fly)
    system_id: int | None = None  # ours; None: the vehicle's (a component of the vehicle we fly)
    component_id: int = COMPANION_COMPONENT_ID
    target_system: int | None = None  # the vehicle to fly when several share the link; None: the first heard
    baud: int | None = None  # serial links whose URL gives no baud rate
    gcs_url: str | None = None  # a ground station to share the vehicle link with (forwarded both ways)
    signing_key: bytes | None = None  # MAVLink 2 signing: sign ours, require it of everything we hear
    fetch_ulog: bool = False  # after the hand-back, a disarmed vehicle's newest log into record_dir/autopilot.ulg
    mcap: bool = True  # the record's topics also in record_dir/flight.mcap (flightctl/viewer)
    # the link's last HEARTBEAT says MAV_STATE_POWEROFF: this program leaves the link (a lockstep SITL free-runs
    # at once); a service that flies again on the same link keeps its component alive between flights (False)
    last_heartbeat_poweroff: bool = True
    foxglove: tuple[str, int] | None = None  # (host, port): a Foxglove WebSocket server for this flight

    @property
    def trims_streams(self) -> bool:
        return self.gcs_url is None if self.trim_streams is None else self.trim_streams

    @property
    def stale_wall(self) -> float:
        """No telemetry for this long (wall) is a lost link: stale_s on the wall clock, at least 1.5 s
        when pacing on the vehicle's clock (lockstep vehicles wait for us; a starved CPU is not a lost link)."""
        if self.stale_wall_s is not None:
            return self.stale_wall_s
        return self.stale_s if self.clock == "wall" else max(1.5, self.stale_s)
