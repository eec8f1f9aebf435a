"""The flight's event loop: polling before sleep in lockstep, asyncio's own otherwise."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest

from flightctl.runtime.event_loop import LOCKSTEP_POLL_S, PollingSelector, poll_s_for, run_flight

TWO_CORES = len(os.sched_getaffinity(0)) >= 2


def test_only_lockstep_polls_and_only_with_a_core_to_spare():
    assert poll_s_for("wall") == 0.0
    assert poll_s_for("vehicle") == 0.0
    assert poll_s_for("lockstep") == (LOCKSTEP_POLL_S if TWO_CORES else 0.0)


def test_the_polling_selector_returns_what_is_ready_and_honours_short_timeouts():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    sel = PollingSelector(poll_s=0.002)
    try:
        import selectors
        sel.register(a, selectors.EVENT_READ)
        assert sel.select(0) == []  # a zero timeout never polls
        start = time.perf_counter()
        assert sel.select(0.0005) == []  # a wait shorter than the poll: only that long
        assert sel.select(0.003) == []  # the poll, then a sleep for the rest
        assert time.perf_counter() - start >= 0.0035
        b.send(b"x")
        ready = sel.select(None)
        assert [key.fileobj for key, _ in ready] == [a]
    finally:
        sel.close()
        a.close()
        b.close()


@pytest.mark.parametrize("clock", ["wall", "lockstep"])
def test_a_flight_loop_on_either_clock_runs_a_udp_exchange_to_its_end(clock):
    """The loop run_flight makes carries datagrams and timers like asyncio's own."""

    async def exchange() -> list[bytes]:
        loop = asyncio.get_running_loop()
        got: list[bytes] = []
        done = asyncio.Event()

        class Echo(asyncio.DatagramProtocol):
            def connection_made(self, transport):
                self.transport = transport

            def datagram_received(self, data, addr):
                self.transport.sendto(data, addr)

        class Client(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                got.append(data)
                if len(got) == 20:
                    done.set()

        server, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
        client, _ = await loop.create_datagram_endpoint(Client, remote_addr=server.get_extra_info("sockname"))
        for i in range(20):
            client.sendto(bytes([i]))
            await asyncio.sleep(0)
        await asyncio.wait_for(done.wait(), 5.0)
        client.close()
        server.close()
        return got

    assert sorted(run_flight(exchange(), clock)) == [bytes([i]) for i in range(20)]
