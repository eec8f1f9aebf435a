"""Link faults on the offboard link: loss, latency, duplicate, reorder, garbage, cut.

Every fault acts on whole UDP datagrams, in one or both directions:

* **down** (vehicle -> client): the bytes the link sends (telemetry bundles, STATUSTEXT,
  command ACKs, PARAM_VALUEs), before they reach the socket;
* **up** (client -> vehicle): the messages of one received datagram, after parsing and the
  signature check, before the autopilot handles them.

Each datagram runs through the active faults in a fixed order: cut, loss, duplicate, reorder,
latency (faults of one kind in file order). Garbage datagrams are put on the wire (or into the
link's parser) past the other faults. Time is simulated time (``clock()``); latency
releases are checked every physics step. Each fault draws from its own seeded generator, so a
run is reproducible from ``--seed`` and one fault's draws do not depend on another's.

Lockstep (sitl/README.md): the faults act on the data, never on the lockstep clock. The batch
terminator (SYSTEM_TIME) is sent past them, and a setpoint that arrives releases its step
even when a fault drops, delays or duplicates what it carries (the server decides that on
arrival, before :meth:`LinkFaults.up` sees the datagram). So a delayed setpoint still releases
the step at once and acts ``delay`` simulated seconds later, a lost one releases the step and
never acts, and a faulted lockstep run stays locked and reproducible.
"""

from __future__ import annotations

import heapq
import itertools
from collections import Counter
from typing import Callable

import numpy as np

from .scenario import Fault

ORDER = {"cut": 0, "loss": 1, "duplicate": 2, "reorder": 3, "latency": 4}


def fault_rng(seed: int, index: int, tag: int) -> np.random.Generator:
    """The generator of one fault: independent of the vehicle's noise and of other faults."""
    return np.random.default_rng([seed % 2**63, tag, index])


class _Stage:
    """One active fault in one direction; ``process(item) -> items passed on now``."""

    def __init__(self, fault: Fault, rng: np.random.Generator, counters: Counter, name: str,
                 direction: str):
        self.fault = fault
        self.direction = direction
        self.rng = rng
        self.counters = counters
        self.name = name               # e.g. "down_loss": counter prefix
        self.held = None

    def process(self, item) -> list:
        raise NotImplementedError

    def finish(self) -> list:
        """The fault ended: items it still holds go on."""
        return []


class _Cut(_Stage):
    def process(self, item) -> list:
        self.counters[f"{self.name}_dropped"] += 1
        return []


class _Loss(_Stage):
    def process(self, item) -> list:
        if self.rng.random() < self.fault["fraction"]:
            self.counters[f"{self.name}_dropped"] += 1
            return []
        return [item]


class _Duplicate(_Stage):
    def process(self, item) -> list:
        if self.rng.random() < self.fault["fraction"]:
            self.counters[f"{self.name}_duplicated"] += 1
            return [item, item]
        return [item]


class _Reorder(_Stage):
    """Hold a datagram (probability ``fraction``) and pass it on right after the next one;
    the datagram that overtakes is not itself held."""

    def process(self, item) -> list:
        if self.held is not None:
            held, self.held = self.held, None
            return [item, held]
        if self.rng.random() < self.fault["fraction"]:
            self.held = item
            self.counters[f"{self.name}_held"] += 1
            return []
        return [item]

    def finish(self) -> list:
        held, self.held = self.held, None
        return [] if held is None else [held]


class _Latency(_Stage):
    """Each datagram released ``mean_s +- U(jitter_s)`` simulated seconds later (datagrams
    may overtake each other when the jitter exceeds their spacing, as on a real network)."""

    def __init__(self, *a, clock: Callable[[], float]):
        super().__init__(*a)
        self.clock = clock
        self.queue: list = []
        self._tie = itertools.count()

    def process(self, item) -> list:
        f = self.fault
        delay = f["mean_s"] + (self.rng.uniform(-f["jitter_s"], f["jitter_s"])
                               if f["jitter_s"] > 0 else 0.0)
        heapq.heappush(self.queue, (self.clock() + max(delay, 0.0), next(self._tie), item))
        self.counters[f"{self.name}_delayed"] += 1
        return []

    def due(self, t_s: float) -> list:
        q = self.queue
        out = []
        while q and q[0][0] <= t_s + 1e-9:
            out.append(heapq.heappop(q)[2])
        return out


_STAGES = {"cut": _Cut, "loss": _Loss, "duplicate": _Duplicate, "reorder": _Reorder}
LINK_RNG_TAG = 0x11F4     # link faults' generators: [seed, LINK_RNG_TAG, fault index]


class LinkFaults:
    """The active link faults of one link. ``send_down(data, addr)`` puts bytes on the wire
    (addr None: every destination); ``deliver_up(msgs, addr)`` hands a datagram's messages to
    the autopilot; ``inject_up(data)`` feeds raw bytes to the link's parser."""

    def __init__(self, seed: int, clock: Callable[[], float],
                 send_down: Callable[[bytes, tuple | None], None],
                 deliver_up: Callable[[list, tuple], None],
                 inject_up: Callable[[bytes], None]):
        self.seed = seed
        self.clock = clock
        self.send_down = send_down
        self.deliver_up = deliver_up
        self.inject_up = inject_up
        self.counters: Counter = Counter()
        self.stages: dict[str, list[_Stage]] = {"down": [], "up": []}
        self.draining: list[_Latency] = []     # ended latency faults with datagrams in flight
        self.garbage: list[dict] = []
        self._rngs: dict[int, np.random.Generator] = {}

    def _rng(self, fault: Fault) -> np.random.Generator:
        if fault.index not in self._rngs:
            self._rngs[fault.index] = fault_rng(self.seed, fault.index, LINK_RNG_TAG)
        return self._rngs[fault.index]

    # ------------------------------------------------------------------ fault events
    def start(self, fault: Fault) -> None:
        d = fault["direction"]
        if fault.kind == "garbage":
            self.garbage.append({"fault": fault, "next_s": self.clock(),
                                 "period_s": 1.0 / fault["rate_hz"],
                                 "dirs": ("down", "up") if d == "both" else (d,)})
            return
        for direction in (("down", "up") if d == "both" else (d,)):
            name = f"{direction}_{fault.kind}"
            if fault.kind == "latency":
                stage = _Latency(fault, self._rng(fault), self.counters, name, direction,
                                 clock=self.clock)
            else:
                stage = _STAGES[fault.kind](fault, self._rng(fault), self.counters, name,
                                            direction)
            lst = self.stages[direction]
            lst.append(stage)
            lst.sort(key=lambda s: (ORDER[s.fault.kind], s.fault.index))

    def end(self, fault: Fault) -> None:
        self.garbage = [g for g in self.garbage if g["fault"] is not fault]
        for direction, lst in self.stages.items():
            for i, stage in enumerate(lst):
                if stage.fault is fault:
                    rest = lst[i + 1:]
                    del lst[i]
                    for item in stage.finish():         # held datagrams go on
                        self._run(direction, item, rest)
                    if isinstance(stage, _Latency) and stage.queue:
                        self.draining.append(stage)     # in flight: still arrives late
                    break

    # ------------------------------------------------------------------ datagrams
    def down(self, data: bytes, addr: tuple | None) -> None:
        self._run("down", (data, addr), self.stages["down"])

    def up(self, msgs: list, addr: tuple) -> None:
        self._run("up", (msgs, addr), self.stages["up"])

    def _run(self, direction: str, item, stages: list) -> None:
        items = [item]
        for stage in stages:
            nxt = []
            for it in items:
                nxt.extend(stage.process(it))
            items = nxt
            if not items:
                return
        for it in items:
            self._emit(direction, it)

    def _emit(self, direction: str, item) -> None:
        if direction == "down":
            self.send_down(*item)
        else:
            self.deliver_up(*item)

    def pump(self, t_s: float) -> None:
        """Every physics step: release delayed datagrams, inject garbage that fell due."""
        for direction, lst in self.stages.items():
            for stage in lst:
                if isinstance(stage, _Latency) and stage.queue:
                    for item in stage.due(t_s):
                        self._emit(direction, item)
        if self.draining:
            for stage in self.draining:
                for item in stage.due(t_s):
                    self._emit(stage.direction, item)
            self.draining = [s for s in self.draining if s.queue]
        for g in self.garbage:
            while g["next_s"] <= t_s + 1e-9:
                g["next_s"] += g["period_s"]
                f = g["fault"]
                rng = self._rng(f)
                for direction in g["dirs"]:
                    n = int(rng.integers(1, f["max_bytes"] + 1))
                    data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
                    self.counters[f"{direction}_garbage"] += 1
                    if direction == "down":
                        self.send_down(data, None)
                    else:
                        self.inject_up(data)
