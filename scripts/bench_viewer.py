#!/usr/bin/env python3
"""What the operator's view costs the 50 Hz loop: tick lateness with and without the Foxglove server.

Flies ``flightctl fly --clock wall`` against the SITL at 1x for ``BENCH_VIEWER_S`` of mission
(default 40 s), in paired runs, alternating: ``mcap`` (the default flight: flight.mcap written,
no server), ``foxglove`` (the same with ``--foxglove`` and a Foxglove client subscribed to every
topic, so the server really sends 9 topics x 50 Hz), and ``no_mcap`` (``--no-mcap``: the record's
CSV only, what the loop cost before flight.mcap). ``BENCH_VIEWER_PAIRS`` rounds (default 3). Each
run waits for a quiet machine (1-minute load < ``BENCH_MAX_LOAD``, 0.7): the figures are the
loop's, not a neighbour's. The target: the p99 with the server within 0.3 ms of without.
"""

from __future__ import annotations

import asyncio
import json
import os
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as lib  # noqa: E402

DURATION_S = float(os.environ.get("BENCH_VIEWER_S", "40"))
PAIRS = int(os.environ.get("BENCH_VIEWER_PAIRS", "3"))
CASES = ("mcap", "foxglove", "no_mcap")


class _Subscriber(threading.Thread):
    """A Foxglove client subscribed to every advertised topic, counting messages (its own event loop)."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.messages, self.stop = url, 0, threading.Event()

    def run(self) -> None:
        import websockets

        async def main():
            t_end = time.monotonic() + 120
            while True:
                try:
                    ws = await websockets.connect(self.url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
                                                  max_size=None)
                    break
                except OSError:
                    if time.monotonic() > t_end:
                        return
                    await asyncio.sleep(0.1)
            async with ws:
                while not self.stop.is_set():
                    try:
                        frame = await asyncio.wait_for(ws.recv(), 0.5)
                    except asyncio.TimeoutError:
                        continue
                    except websockets.exceptions.ConnectionClosed:
                        return
                    if isinstance(frame, str):
                        doc = json.loads(frame)
                        if doc.get("op") == "advertise":
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": ch["id"], "channelId": ch["id"]} for ch in doc["channels"]]}))
                    elif frame[0] == 1:
                        struct.unpack_from("<IQ", frame, 1)
                        self.messages += 1

        asyncio.run(main())


def _run(case: str) -> dict:
    load = lib.wait_quiet()
    extra, sub = [], None
    if case == "foxglove":
        port = lib.free_port()
        extra = ["--foxglove", f"127.0.0.1:{port}"]
        sub = _Subscriber(f"ws://127.0.0.1:{port}")
        sub.start()
    elif case == "no_mcap":
        extra = ["--no-mcap"]
    flight = lib.WallFlight(DURATION_S, *extra)
    result = flight.finish()
    if sub is not None:
        sub.stop.set()
        sub.join(5)
        result["client_messages"] = sub.messages
    return {"case": case, "load_at_start": load, **result}


def _brief(r: dict) -> dict:
    t = r.get("tick_lateness_ms", {})
    return {"p50_ms": t.get("p50"), "p99_ms": t.get("p99"), "max_ms": t.get("max"), "overruns": r.get("overruns"),
            "load_at_start": round(r["load_at_start"], 2), "exit_code": r["exit_code"]}


def run() -> dict:
    runs = []
    for n in range(PAIRS):
        order = CASES if n % 2 == 0 else tuple(reversed(CASES))  # alternate which goes first
        for case in order:
            print(f"bench viewer: round {n + 1}/{PAIRS} {case}", file=sys.stderr, flush=True)
            runs.append(_run(case))
    by_case = {c: [r for r in runs if r["case"] == c] for c in CASES}
    import numpy as np

    def med(case, key):
        vals = [r["tick_lateness_ms"][key] for r in by_case[case] if r.get("tick_lateness_ms")]
        return float(np.median(vals)) if vals else None

    pairs = [f["tick_lateness_ms"]["p99"] - m["tick_lateness_ms"]["p99"]
             for f, m in zip(by_case["foxglove"], by_case["mcap"])]
    return {
        "what": f"fly --clock wall vs the SITL at 1x, {DURATION_S:g} s mission, {PAIRS} rounds of {', '.join(CASES)}",
        "median_p50_ms": {c: med(c, "p50") for c in CASES}, "median_p99_ms": {c: med(c, "p99") for c in CASES},
        "foxglove_minus_mcap_p99_ms_per_round": pairs,
        "target": "p99 with the Foxglove server (a client subscribed to every topic) within 0.3 ms of without",
        "runs": [{**_brief(r), "case": r["case"], "client_messages": r.get("client_messages"),
                  "viewer": r.get("viewer")} for r in runs],
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
