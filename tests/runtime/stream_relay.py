"""A relay between the SITL's UDP offboard link and a byte stream: a TCP server, a TCP client,
or a pseudo-terminal (a real tty device that pyserial opens like a USB or UART port).

    SITL --(UDP to udp_port)--> relay --(stream)--> flightctl
    flightctl --(stream)--> relay --(one frame per datagram)--> SITL

The SITL parses each datagram as whole frames, so bytes from the stream are cut into frames
with pymavlink's parser before they are sent on. Runs in a thread; 127.0.0.1 only.
"""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty

from flightctl.mavlink import codec


class StreamRelay:
    """``mode``: ``tcp-server`` (flightctl connects to :attr:`tcp_port`), ``tcp-client`` (the relay
    connects to flightctl's tcpin port ``connect_port``), or ``pty`` (flightctl opens :attr:`device`)."""

    def __init__(self, udp_port: int, mode: str, connect_port: int | None = None, link_path=None):
        self.mode = mode
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", udp_port))
        self.sitl_addr = None
        self.connect_port = connect_port
        self.listener = self.stream = None
        self.master_fd = self.slave_fd = None
        self.device = ""
        self.tcp_port = 0
        if mode == "tcp-server":
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(("127.0.0.1", 0))
            self.listener.listen(1)
            self.tcp_port = self.listener.getsockname()[1]
        elif mode == "pty":
            # ``link_path``: a stable name for the device (like /dev/serial/by-id/...), so that a
            # replugged port (a new pty) is found where the old one was
            self.link_path = link_path
            self._lock = threading.Lock()
            self._plug()
        elif mode != "tcp-client":
            raise ValueError(mode)
        self.frames_to_sitl = self.bytes_to_client = 0
        self._parser = codec.new_mavlink()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _plug(self) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.master_fd)
        self.device = os.ttyname(self.slave_fd)
        if self.link_path is not None:
            os.symlink(self.device, self.link_path)
            self.device = str(self.link_path)

    def unplug(self) -> None:
        """The USB cable pulled: the device is gone (reads fail, the name disappears)."""
        with self._lock:
            if self.link_path is not None:
                os.unlink(self.link_path)
            for fd in (self.master_fd, self.slave_fd):
                os.close(fd)
            self.master_fd = self.slave_fd = None

    def replug(self) -> None:
        """Plugged back in: a new device under the same name."""
        with self._lock:
            self._plug()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2)
        for s in (self.udp, self.listener, self.stream):
            if s is not None:
                s.close()
        for fd in (self.master_fd, self.slave_fd):
            if fd is not None:
                os.close(fd)
        if self.mode == "pty" and self.link_path is not None and os.path.islink(self.link_path):
            os.unlink(self.link_path)

    # -- the stream side --------------------------------------------------------------------
    def _stream_fd(self):
        if self.mode == "pty":
            return self.master_fd
        return self.stream

    def _write_stream(self, data: bytes) -> None:
        try:
            if self.mode == "pty":
                if self.master_fd is None:
                    return  # unplugged: the vehicle's bytes go nowhere
                os.write(self.master_fd, data)
            elif self.stream is not None:
                self.stream.sendall(data)
            else:
                return
            self.bytes_to_client += len(data)
        except OSError:
            pass

    def _read_stream(self) -> bytes:
        try:
            if self.mode == "pty":
                return os.read(self.master_fd, 4096)
            data = self.stream.recv(4096)
            if not data:  # the client closed: wait for the next one
                self.stream.close()
                self.stream = None
            return data
        except OSError:
            return b""

    def _connect_out(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.connect(("127.0.0.1", self.connect_port))
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as mavlink-router: frames leave at once
            self.stream = s
        except OSError:
            s.close()
            time.sleep(0.05)  # flightctl's tcpin server is not up yet

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.mode == "tcp-client" and self.stream is None:
                self._connect_out()
            readers = [self.udp]
            if self.listener is not None:
                readers.append(self.listener)
            if self._stream_fd() is not None:
                readers.append(self._stream_fd())
            if self.mode == "pty":
                self._lock.acquire()
                if self.master_fd is None:
                    readers = [self.udp]
            try:
                r, _, _ = select.select(readers, [], [], 0.05)
            finally:
                if self.mode == "pty":
                    self._lock.release()
            for src in r:
                if src is self.udp:
                    try:
                        data, self.sitl_addr = self.udp.recvfrom(65535)
                    except OSError:
                        continue
                    self._write_stream(data)
                elif src is self.listener:
                    conn, _ = self.listener.accept()
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    if self.stream is not None:
                        self.stream.close()
                    self.stream = conn
                else:
                    data = self._read_stream()
                    if data and self.sitl_addr is not None:
                        for msg in self._parser.parse_buffer(data) or []:
                            if msg.get_type() != "BAD_DATA":
                                self.udp.sendto(msg.get_msgbuf(), self.sitl_addr)
                                self.frames_to_sitl += 1
