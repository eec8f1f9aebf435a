"""UDP links that own the sockets (non-blocking, select-based; never pymavlink's recv_match).

A :class:`UdpLink` is one PX4-style MAVLink port: it binds a local port, always sends to a
configured remote (e.g. 127.0.0.1:14540), and once it hears from a peer it also sends to that
peer's address (PX4 SITL behaviour, so ``udpout`` clients work as well as ``udpin`` ones).
Each link has its own encoder (its own sequence numbers) and a parser per peer address.
With a :class:`~sitl.mavlink.signing.SigningConfig` the encoder signs every frame with the link's own
link id and every parser (peers' and the throwaway one for unknown senders) requires the key.
With a :class:`~sitl.faults.link_faults.LinkFaults` in ``faults`` every datagram sent goes through
the fault pipeline first (unless ``bypass_faults``: the lockstep clock, fault announcements).
"""

from __future__ import annotations

import os
import select
import socket
import time
from collections import Counter, OrderedDict

from . import codec
from .signing import SigningConfig

MAX_PEERS = 8
BUNDLE_BYTES = 1200        # several MAVLink frames per datagram, like PX4's UDP send buffer


class UdpLink:
    def __init__(self, name: str, bind_host: str, bind_port: int, remote: tuple[str, int] | None,
                 system_id: int, component_id: int = 1, signing: SigningConfig | None = None,
                 link_id: int = 0):
        self.name = name
        self.signing = signing
        self.link_id = link_id
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            pass
        self.sock.bind((bind_host, bind_port))
        self.local_port = self.sock.getsockname()[1]
        self.remote = remote
        self.peers: OrderedDict[tuple, codec.MAV.MAVLink] = OrderedDict()
        self.mav = codec.new_mavlink(system_id, component_id, signing, link_id)
        self.counters: Counter = Counter()
        self.last_rx_addr: tuple | None = None
        self._out = bytearray()
        self.faults = None            # sitl.faults.link_faults.LinkFaults (fault injection) or None
        self._held: list[tuple[bytes, tuple | None]] | None = None     # see hold()

    def fileno(self) -> int:
        return self.sock.fileno()

    def destinations(self) -> list[tuple]:
        dests = [] if self.remote is None else [self.remote]
        for p in self.peers:
            if p not in dests:
                dests.append(p)
        return dests

    def send(self, data: bytes, bypass_faults: bool = False) -> None:
        """Send one datagram to every destination (through the link faults, if any), after what is
        queued: frames leave in the order they were framed (sequence numbers, signing time stamps)."""
        if self._out:
            self.flush()
        self._send(data, bypass_faults)

    def _send(self, data: bytes, bypass_faults: bool = False) -> None:
        if self.faults is not None and not bypass_faults:
            self.faults.down(data, None)
            return
        self.send_now(data)

    def hold(self) -> None:
        """From now on keep what would go on the wire, in order, until :meth:`release` (a lockstep
        server computing a batch ahead holds its frames until the client has answered the last one)."""
        if self._held is None:
            self._held = []

    def release(self) -> None:
        """Send what :meth:`hold` kept, in order, and stop holding. Consecutive datagrams to the same
        destinations share one datagram (up to BUNDLE_BYTES): they are whole frames, and one system call
        is cheaper than several. Not with link faults: a fault acts on a datagram, and what it did to
        each (duplicated, reordered, garbled) must reach the client as it did it."""
        held, self._held = self._held, None
        if not held:
            return
        data, addr = held[0]
        for nxt, nxt_addr in held[1:]:
            if nxt_addr == addr and len(data) + len(nxt) <= BUNDLE_BYTES and self.faults is None:
                data += nxt
                continue
            self.send_past_faults(data, addr)
            data, addr = nxt, nxt_addr
        self.send_past_faults(data, addr)

    @property
    def holding(self) -> bool:
        return self._held is not None

    def send_past_faults(self, data: bytes, addr: tuple | None) -> None:
        """One datagram past any link fault: to ``addr``, or (None) to every destination."""
        if addr is None:
            self.send_now(data)
        else:
            self.send_to_now(data, addr)

    def send_now(self, data: bytes, past_hold: bool = False) -> None:
        """Send one datagram to every destination, past any link fault (and, with ``past_hold``, past a
        :meth:`hold`)."""
        if self._held is not None and not past_hold:
            self._held.append((data, None))
            return
        for addr in self.destinations():
            try:
                self.sock.sendto(data, addr)
                self.counters["tx_packets"] += 1
            except (BlockingIOError, ConnectionRefusedError):
                self.counters["tx_dropped"] += 1      # nobody listening yet / buffer full
            except OSError:
                self.counters["tx_errors"] += 1

    def queue(self, data: bytes) -> None:
        """Append a frame to the outgoing datagram; sent by :meth:`flush` (or when full).

        PX4 does the same on UDP: the frames of one loop iteration share a datagram, which
        costs one system call instead of one per frame. Receivers parse all frames in it.
        """
        if len(self._out) + len(data) > BUNDLE_BYTES:
            self.flush()
        self._out += data

    def flush(self) -> None:
        if self._out:
            data = bytes(self._out)
            self._out.clear()
            self._send(data)

    def send_msg(self, msg, bypass_faults: bool = False) -> None:
        """Frame a pymavlink message with this link's sequence number and send it."""
        self.send(codec.pack(self.mav, msg), bypass_faults)

    def send_msg_to(self, msg, addr: tuple) -> None:
        self.send_to(codec.pack(self.mav, msg), addr)

    def send_to(self, data: bytes, addr: tuple) -> None:
        """A reply to one address (through the link faults, if any), after what is queued."""
        if self._out:
            self.flush()
        if self.faults is not None:
            self.faults.down(data, addr)
            return
        self.send_to_now(data, addr)

    def send_to_now(self, data: bytes, addr: tuple) -> None:
        if self._held is not None:
            self._held.append((data, addr))
            return
        try:
            self.sock.sendto(data, addr)
        except OSError:
            self.counters["tx_errors"] += 1

    def poll(self, max_datagrams: int = 256) -> list[tuple]:
        """Read what is waiting (non-blocking): list of (message, peer address)."""
        return [(m, addr) for msgs, addr in self.poll_datagrams(max_datagrams) for m in msgs]

    def poll_datagrams(self, max_datagrams: int = 256) -> list[tuple]:
        """Read what is waiting (non-blocking): (messages, peer address) per datagram."""
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:          # e.g. ICMP port unreachable reported on Linux
                self.counters["rx_errors"] += 1
                continue
            msgs = self.parse(data, addr)
            if msgs:
                out.append((msgs, addr))
        return out

    def parse(self, data: bytes, addr: tuple) -> list:
        """One received datagram -> its valid messages (rejects counted, peer learned)."""
        self.counters["rx_datagrams"] += 1
        if len(data) > codec.MAX_DATAGRAM_BYTES:
            self.counters["rx_oversize"] += 1
            return []
        parser = self._parser_for(addr)
        msgs, rejects = codec.parse_datagram_counts(parser, data)
        self.counters.update(rejects)
        if msgs:
            self.last_rx_addr = addr
            self._learn(addr)
        self.counters["rx_messages"] += len(msgs)
        return msgs

    def _parser_for(self, addr: tuple):
        p = self.peers.get(addr)
        if p is None:
            return self._new_parser()         # unknown sender: parse with a throwaway
        return p

    def _learn(self, addr: tuple) -> None:
        """Remember a peer that sent valid MAVLink (bounded, least recently heard evicted)."""
        if addr in self.peers:
            self.peers.move_to_end(addr)
            return
        self.peers[addr] = self._new_parser()
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    def _new_parser(self):
        # with signing, every parser shares the vehicle's replay table (SigningConfig.streams)
        return codec.new_mavlink(0, 0, self.signing)

    def close(self) -> None:
        self.sock.close()


def wait_readable(links: list[UdpLink], timeout_s: float, poll_s: float = 0.0) -> bool:
    """Wait up to timeout_s until any link has data; True if one has. The first ``poll_s`` of it
    polls (never sleeps), the rest sleeps in select.

    A process that sleeps in select is woken by the kernel when a datagram comes, which on a
    virtual machine costs tens of microseconds per wake (the idle core's exit from halt): more than
    a lockstep client takes to answer. Polling keeps the core awake for that long; sched_yield
    between polls gives the core to anything else that wants it."""
    if timeout_s < 0:
        timeout_s = 0.0
    start = time.perf_counter()
    end = start + min(poll_s, timeout_s)
    while end > start:
        r, _, _ = select.select(links, [], [], 0.0)
        if r:
            return True
        now = time.perf_counter()
        if now >= end:
            timeout_s = max(0.0, timeout_s - (now - start))
            break
        os.sched_yield()
    r, _, _ = select.select(links, [], [], timeout_s)
    return bool(r)
