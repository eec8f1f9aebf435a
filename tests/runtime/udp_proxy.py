"""A UDP relay between the SITL and flightctl that can cut, corrupt or inject traffic.

    SITL --(to listen_port)--> proxy --(from relay socket)--> flightctl (client_port)
    flightctl --(to relay socket)--> proxy --(from listen socket)--> SITL

Runs in a thread; everything stays on 127.0.0.1.
"""

from __future__ import annotations

import random
import select
import socket
import threading


class UdpProxy:
    def __init__(self, listen_port: int, client_port: int, seed: int = 0):
        self.listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen.bind(("127.0.0.1", listen_port))
        self.relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.relay.bind(("127.0.0.1", 0))
        self.client = ("127.0.0.1", client_port)
        self.sitl_addr = None
        self.cut_downlink = False
        self.corrupt_fraction = 0.0
        self.garbage_every = 0
        self.inject: list[bytes] = []
        self.forwarded = self.corrupted = self.dropped = self.injected = 0
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2)
        self.listen.close()
        self.relay.close()

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            r, _, _ = select.select([self.listen, self.relay], [], [], 0.05)
            for sock in r:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.listen:  # SITL -> flightctl
                    self.sitl_addr = addr
                    if self.cut_downlink:
                        self.dropped += 1
                        continue
                    n += 1
                    while self.inject:
                        self.relay.sendto(self.inject.pop(0), self.client)
                        self.injected += 1
                    if self.garbage_every and n % self.garbage_every == 0:
                        self.relay.sendto(bytes(self._rng.getrandbits(8) for _ in range(self._rng.randint(1, 300))),
                                          self.client)
                        self.injected += 1
                    if self.corrupt_fraction and self._rng.random() < self.corrupt_fraction:
                        b = bytearray(data)
                        b[self._rng.randrange(len(b))] ^= 1 << self._rng.randrange(8)
                        data = bytes(b)
                        self.corrupted += 1
                    self.relay.sendto(data, self.client)
                    self.forwarded += 1
                elif self.sitl_addr is not None:  # flightctl -> SITL
                    self.listen.sendto(data, self.sitl_addr)
