"""The fleet as ``flightctl watch`` shows it: one row per vehicle, sorted, filtered, paged. Pure.

The collector (``flightctl.commands.watch_cmd``) keeps only the newest raw payload of each
vehicle's status and telemetry and when it arrived; this module turns those into rows when they
are shown (a thousand vehicles at 10 Hz are ten thousand messages a second: parsing each one as
it arrives would cost more than the broker). A vehicle is *stale* when no telemetry of it
arrived in the last ``stale_s`` (wall time of the watcher, not the vehicle's clock: a vehicle
whose clock is off is still fresh), or when its status says it is offline.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

DEFAULT_STALE_S = 3.0
SORT_KEYS = ("id", "state", "age", "lateness")


@dataclass
class FleetSeen:
    """What a watcher has heard: vehicle id -> newest payload (bytes) and its arrival (monotonic s)."""

    status: dict[str, bytes] = field(default_factory=dict)
    telemetry: dict[str, bytes] = field(default_factory=dict)
    arrived_s: dict[str, float] = field(default_factory=dict)  # the newest telemetry's arrival
    messages: int = 0

    def take(self, topic: str, payload: bytes, now_s: float) -> None:
        """One message of ``flightctl/<id>/<leaf>`` (anything else is not ours and ignored)."""
        parts = topic.split("/")
        if len(parts) != 3 or parts[0] != "flightctl":
            return
        self.messages += 1
        if parts[2] == "telemetry":
            self.telemetry[parts[1]] = payload
            self.arrived_s[parts[1]] = now_s
        elif parts[2] == "status":
            self.status[parts[1]] = payload


def _doc(payload: bytes | None) -> dict | None:
    if payload is None:
        return None
    try:
        doc = json.loads(payload)
    except (TypeError, ValueError):
        return None  # not ours
    return doc if isinstance(doc, dict) else None


def fleet_row(vehicle_id: str, status: dict | None, telemetry: dict | None, now_unix_s: float,
              received_age_s: float | None = None, stale_s: float = DEFAULT_STALE_S) -> dict:
    """One vehicle as ``watch`` shows it: its retained status and its newest telemetry."""
    t = telemetry or {}
    age = now_unix_s - t["t_unix_s"] if isinstance(t.get("t_unix_s"), (int, float)) else None
    online = bool(status and status.get("online"))
    stale = (not online) or received_age_s is None or received_age_s > stale_s
    return {"vehicle_id": vehicle_id, "online": online, "stale": stale,
            "version": (status or {}).get("version"), "gains": (status or {}).get("gains"),
            "controller": t.get("controller", (status or {}).get("controller")),
            "state": t.get("state"), "mode": t.get("mode"), "armed": t.get("armed"),
            "vn_mps": t.get("vn_mps"), "ve_mps": t.get("ve_mps"),
            "target_vn_mps": t.get("target_vn_mps"), "target_ve_mps": t.get("target_ve_mps"),
            "z_m": t.get("z_m"), "loop": t.get("loop"), "telemetry_age_s": age,
            "received_age_s": received_age_s}


def rows(seen: FleetSeen, now_unix_s: float, now_s: float, stale_s: float = DEFAULT_STALE_S) -> list[dict]:
    """Every vehicle heard of (by status or telemetry), unsorted."""
    out = []
    for vid in set(seen.status) | set(seen.telemetry):
        arrived = seen.arrived_s.get(vid)
        out.append(fleet_row(vid, _doc(seen.status.get(vid)), _doc(seen.telemetry.get(vid)), now_unix_s,
                             None if arrived is None else now_s - arrived, stale_s))
    return out


def _lateness(row: dict) -> float:
    loop = row.get("loop") if isinstance(row.get("loop"), dict) else {}
    x = loop.get("lateness_p99_ms")
    return float(x) if isinstance(x, (int, float)) else -1.0


def select(all_rows: list[dict], sort: str = "id", state: str | None = None, stale: bool | None = None,
           page: int = 1, page_size: int | None = None) -> tuple[list[dict], dict]:
    """Filter (``state``: the flight state, or ``offline``; ``stale``: only stale / only fresh), sort
    (``id``; ``state`` then id; ``age``: the stalest first; ``lateness``: the worst loop first) and
    page (1-based; ``page_size`` None: all). Returns (the page, what was shown of how many)."""
    if sort not in SORT_KEYS:
        raise ValueError(f"sort must be one of {', '.join(SORT_KEYS)} (got {sort!r})")
    picked = all_rows
    if state is not None:
        picked = [r for r in picked if (not r["online"] if state == "offline" else r["state"] == state)]
    if stale is not None:
        picked = [r for r in picked if r["stale"] == stale]
    keys = {"id": lambda r: r["vehicle_id"],
            "state": lambda r: (r["state"] or "~", r["vehicle_id"]),
            "age": lambda r: (-(r["received_age_s"] if r["received_age_s"] is not None else float("inf")),
                              r["vehicle_id"]),
            "lateness": lambda r: (-_lateness(r), r["vehicle_id"])}
    picked = sorted(picked, key=keys[sort])
    pages = 1 if not page_size else max(1, -(-len(picked) // page_size))
    page = min(max(1, page), pages)
    shown = picked if not page_size else picked[(page - 1) * page_size:page * page_size]
    return shown, {"total": len(all_rows), "matching": len(picked), "page": page, "pages": pages,
                   "stale": sum(r["stale"] for r in all_rows), "by_state": counts(all_rows)}


def counts(all_rows: list[dict]) -> dict[str, int]:
    """How many vehicles in each state (``offline`` for those whose status says so)."""
    out: dict[str, int] = {}
    for r in all_rows:
        key = r["state"] if r["online"] else "offline"
        key = key or "unknown"
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))
