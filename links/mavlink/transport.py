"""Byte transports for MAVLink: UDP (udpin/udpout) and serial, on the asyncio loop.

URLs:

* ``udpin://HOST:PORT``  listen on HOST:PORT (``udpin://:14540`` means 127.0.0.1). Replies go to
  the address each system id last spoke from; nothing can be sent before a peer has spoken.
* ``udpout://HOST:PORT`` send to HOST:PORT from a socket bound to 127.0.0.1:0. A non-loopback
  HOST needs an explicit bind address: ``udpout://10.0.0.2:14550?bind=10.0.0.1`` (or ``bind=`` kwarg).
* ``serial:///dev/ttyACM0:57600`` (pyserial, imported only when used).

Every transport delivers whole chunks to ``on_data(data, addr, t_recv)``: one datagram for UDP (so a
malformed datagram cannot corrupt the next one) with its arrival time (``None``: the receiver stamps it),
whatever is available for serial.
"""

from __future__ import annotations

import asyncio
import ipaddress
import os
import platform
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

from links.errors import LinkConfigError, LinkError

Addr = tuple[str, int]
OnData = Callable[[bytes, "Addr | None", "float | None"], None]

LOOPBACK = "127.0.0.1"
DEFAULT_BAUD = 57600


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed link URL."""

    scheme: str  # "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    bind_host: str = LOOPBACK
    bind_port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _port(text: str, url: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise LinkConfigError(f"link url {url!r}: port {text!r} is not an integer") from None
    if not 0 <= p <= 65535:
        raise LinkConfigError(f"link url {url!r}: port {p} out of range 0..65535")
    return p


def parse_url(url: str, bind: str | None = None) -> LinkUrl:
    """Parse a link URL; raises LinkConfigError naming the bad part.

    ``bind`` (or ``?bind=HOST[:PORT]`` in the URL) sets the local address of a udpout socket.
    """
    if not isinstance(url, str) or "://" not in url:
        raise LinkConfigError(f"link url {url!r} is invalid; expected udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/X:BAUD")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme == "serial":
        dev, sep, baud = rest.rpartition(":")
        if not sep:
            dev, baud = rest, str(DEFAULT_BAUD)
        if not dev:
            raise LinkConfigError(f"link url {url!r}: serial device path missing")
        try:
            b = int(baud)
        except ValueError:
            raise LinkConfigError(f"link url {url!r}: baud rate {baud!r} is not an integer") from None
        if b <= 0:
            raise LinkConfigError(f"link url {url!r}: baud rate must be > 0")
        return LinkUrl("serial", device=dev, baud=b)
    if scheme not in ("udpin", "udpout"):
        hint = " ('udp://' is ambiguous: use udpin:// to listen or udpout:// to connect)" if scheme == "udp" else ""
        raise LinkConfigError(f"link url {url!r}: scheme {scheme!r} unsupported; allowed: udpin, udpout, serial{hint}")
    parts = urlsplit(f"x://{rest}")
    query = parse_qs(parts.query)
    if "bind" in query:
        bind = query["bind"][0]
    hostport = parts.netloc
    host, sep, port_s = hostport.rpartition(":")
    if not sep:
        raise LinkConfigError(f"link url {url!r}: port missing (HOST:PORT)")
    host = host.strip("[]")
    port = _port(port_s, url)
    if scheme == "udpin":
        host = host or LOOPBACK
        if bind is not None:
            raise LinkConfigError(f"link url {url!r}: 'bind' applies to udpout only; udpin binds its own HOST")
        return LinkUrl("udpin", host=host, port=port, bind_host=host, bind_port=port)
    if not host:
        raise LinkConfigError(f"link url {url!r}: udpout needs a remote HOST")
    if port == 0:
        raise LinkConfigError(f"link url {url!r}: udpout needs a remote port > 0")
    bind_host, bind_port = LOOPBACK, 0
    if bind is not None:
        bh, sep, bp = bind.rpartition(":")
        if sep and bh:
            bind_host, bind_port = bh.strip("[]"), _port(bp, url)
        else:
            bind_host = bind
    elif not _is_loopback(host):
        raise LinkConfigError(
            f"link url {url!r}: remote host {host} is not loopback, so the local bind address must be explicit; "
            f"add ?bind=<local ip> (e.g. udpout://{host}:{port}?bind=0.0.0.0)"
        )
    return LinkUrl("udpout", host=host, port=port, bind_host=bind_host, bind_port=bind_port)


class Transport:
    """Base: a byte pipe on the loop. ``send(data, addr)`` never blocks."""

    url: LinkUrl
    local_addr: Addr | None = None

    def send(self, data: bytes, addr: Addr | None = None) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def needs_peer(self) -> bool:
        """True when nothing can be sent before a peer address is known (udpin)."""
        return False


def _so_timestampns() -> int | None:
    """SO_TIMESTAMPNS (the kernel stamps each datagram on arrival, CLOCK_REALTIME, a struct timespec) where the
    platform has it: Python's socket module does not export it; Linux's generic value is 35 (asm-generic/socket.h:
    x86, arm, arm64, riscv, powerpc, s390...; alpha, mips, parisc and sparc number it otherwise and fall back)."""
    value = getattr(socket, "SO_TIMESTAMPNS", None)
    if value is not None:
        return int(value)
    if sys.platform.startswith("linux") and not platform.machine().lower().startswith(("alpha", "mips", "parisc", "sparc")):
        return 35
    return None


_SO_TIMESTAMPNS = _so_timestampns()
_TIMESPEC = struct.Struct("@ll")  # the timespec of SO_TIMESTAMPNS(_OLD): time_t and long, both the native long
#: a kernel stamp older than this (or in the future) is not trusted (a wall-clock step between the stamp and
#: the drain): the datagram is stamped at the drain instead
_MAX_STAMP_AGE_S = 1.0
#: datagrams that arrive while a drain runs are stamped after its realtime sample: this much is plausible
_MAX_STAMP_AHEAD_S = 0.1
#: datagrams read per readable event before the loop gets control back (the rest on the next pass)
_READ_BATCH = 64
_RECV_SIZE = 65535  # a whole UDP datagram: never truncated (a MAVLink datagram may carry several frames)


class UdpTransport(Transport):
    """A UDP socket read by the loop's reader callback or, on demand, by :meth:`drain` (the tick's read).

    The socket is this object's own (``loop.add_reader`` and non-blocking ``recvmsg_into`` / ``sendto``, no
    asyncio datagram transport), so reading can leave the event loop's selector (:meth:`pause_events`) while
    a periodic reader drains it, and come back (:meth:`resume_events`). Either way every datagram goes to
    ``on_data(data, addr, t_recv)`` with ``t_recv`` its arrival time on ``clock``: the kernel's receive
    stamp (SO_TIMESTAMPNS, Linux) mapped onto ``clock`` with the offset ``clock() - time.time()`` sampled at
    the read; where the platform has no such stamp (or it is implausible: a wall-clock step) the read time.

    ``send`` never blocks: a datagram the kernel cannot take now (a full send buffer) is dropped and counted
    (``tx_dropped``), as UDP may drop it on the wire (MAVLink senders repeat what matters: commands, setpoints).

    ``probe_reads`` (Linux): a drain asks a private epoll set with a zero timeout whether another datagram
    waits (about a quarter of the cost of the read that would fail with BlockingIOError: one epoll_wait, no
    exception) and stops when none does. The answer is the kernel's readiness of the same socket, so a
    drain reads exactly what it read without it (a zero-length datagram makes the socket readable as well;
    epoll reports a pending socket error whatever it was asked, and the read then reports it as before).
    False: the reference (read until the read fails).
    """

    probe_reads = True

    def __init__(self, url: LinkUrl, on_data: OnData, clock: Callable[[], float] = time.monotonic) -> None:
        self.url = url
        self.on_data = on_data
        self.clock = clock
        self.errors = 0
        self.tx_dropped = 0
        self.last_error = ""
        self.kernel_stamps = False
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reading = False
        self._closed = False
        self._ancsize = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
        self._epoll: Any = None
        self.remote: Addr | None = (url.host, url.port) if url.scheme == "udpout" else None

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.url.bind_host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            # Larger receive buffer: telemetry bursts of several vehicles share one socket.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((self.url.bind_host, self.url.bind_port))
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot bind UDP {self.url.bind_host}:{self.url.bind_port} for {self.url}: {exc}") from exc
        if _SO_TIMESTAMPNS is not None and self._ancsize:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                self.kernel_stamps = False  # documented fallback: stamped at the read
        if hasattr(select, "epoll"):
            try:
                ep = select.epoll(1)
            except OSError:
                pass  # (no descriptor left): drains read until the read fails, as without the probe
            else:
                ep.register(sock.fileno(), select.EPOLLIN)
                self._epoll = ep
        self._sock = sock
        name = sock.getsockname()
        self.local_addr = (name[0], name[1])
        self.resume_events()

    @property
    def needs_peer(self) -> bool:
        return self.url.scheme == "udpin"

    @property
    def reading_events(self) -> bool:
        """The socket is in the loop's selector (every datagram wakes the loop)."""
        return self._reading

    def pause_events(self) -> None:
        """Take the socket out of the selector: only :meth:`drain` reads it until :meth:`resume_events`."""
        if self._reading and self._loop is not None and self._sock is not None:
            self._loop.remove_reader(self._sock.fileno())
            self._reading = False

    def resume_events(self) -> None:
        """Put the socket (back) into the selector: the loop reads each datagram as it arrives."""
        if not self._reading and not self._closed and self._loop is not None and self._sock is not None:
            self._loop.add_reader(self._sock.fileno(), self._readable)
            self._reading = True

    def _readable(self) -> None:
        self.drain(_READ_BATCH)

    def drain(self, limit: int = 1024, *, probe_first: bool = False) -> int:
        """Read every datagram waiting in the socket (at most ``limit``) without blocking, each to ``on_data``
        with its arrival time; returns how many were read. ``probe_first``: ask the probe before the first read
        too (a drain that expects an empty socket, e.g. a refresh between ticks)."""
        sock = self._sock
        if sock is None or self._closed:
            return 0
        probe = self._epoll.poll if self._epoll is not None and self.probe_reads else None
        if probe_first and probe is not None and not probe(0):
            return 0
        n = 0
        real0: float | None = None
        offset = 0.0
        anc = self._ancsize
        while n < limit:
            try:
                # recvmsg, not recvmsg_into a kept buffer and a copy: CPython shrinks its buffer in place, ~1.5 us less
                data, ancdata, _flags, addr = sock.recvmsg(_RECV_SIZE, anc)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                # ICMP port unreachable on loopback while the peer is not up yet: count, keep going (and say it later).
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                break  # (a socket error is reported once; the next read goes on)
            n += 1
            t: float | None = None
            if ancdata:
                level, kind, cdata = ancdata[0]
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(cdata)
                    if real0 is None:
                        real0 = time.time()
                        offset = self.clock() - real0  # realtime -> clock, sampled once per drain
                    stamp = sec + nsec * 1e-9
                    if -_MAX_STAMP_AHEAD_S <= real0 - stamp <= _MAX_STAMP_AGE_S:
                        t = stamp + offset
            self.on_data(data, (addr[0], addr[1]), t)
            if self._closed:
                break
            if probe is not None and not probe(0):
                break  # nothing else waits: the read that would fail is skipped
        return n

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        sock = self._sock
        if sock is None or self._closed:
            raise LinkError(f"link {self.url} is closed")
        dest = addr or self.remote
        if dest is None:
            return  # udpin without a known peer: nothing to send to yet
        try:
            sock.sendto(data, dest)
        except (BlockingIOError, InterruptedError):
            self.tx_dropped += 1
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        if self._closed:
            return
        self.pause_events()
        self._closed = True
        if self._epoll is not None:
            self._epoll.close()
        if self._sock is not None:
            self._sock.close()


class SerialTransport(Transport):
    """pyserial port read through the loop's reader callback (POSIX), re-opened when it goes away.

    A USB telemetry radio or flight controller that is unplugged (or resets) makes the port return EOF or
    EIO forever: left registered, the reader callback would spin the loop at 100 % CPU. Instead the port is
    closed (``disconnects`` += 1) and re-opened every ``REOPEN_PERIOD_S`` until the device is back
    (``reconnects`` += 1); meanwhile :meth:`send` drops and counts (``dropped``), so the app's ticks go on
    and its watchdogs see the loss as a HEARTBEAT / telemetry age. Only :meth:`close` ends it.
    """

    READ_CHUNK = 4096
    #: bytes waiting for a slow serial port before new packets are dropped (~1 s at 57600 baud)
    MAX_PENDING_BYTES = 8192
    #: how often a lost port is tried again
    REOPEN_PERIOD_S = 0.5

    def __init__(self, url: LinkUrl, on_data: OnData) -> None:
        self.url = url
        self.on_data = on_data
        self._ser: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._out = bytearray()
        self._closed = False
        self._reopen_task: asyncio.Task[None] | None = None
        self.errors = 0
        self.dropped = 0
        self.disconnects = 0
        self.reconnects = 0
        self.last_error = ""

    @property
    def connected(self) -> bool:
        """The port is open (False while it is lost and being re-opened, and after close)."""
        return self._ser is not None

    def _open_port(self) -> None:
        import serial  # lazily: only serial links need pyserial

        try:
            ser = serial.Serial(self.url.device, self.url.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open serial port {self.url.device} at {self.url.baud} baud: {exc}") from exc
        self._ser = ser
        assert self._loop is not None
        self._loop.add_reader(ser.fileno(), self._readable)

    async def open(self) -> None:
        try:
            import serial  # noqa: F401 - lazily: only serial links need pyserial
        except ImportError as exc:
            raise LinkConfigError(f"link url {self.url}: serial links need pyserial (pip install pyserial)") from exc
        self._loop = asyncio.get_running_loop()
        self._open_port()

    def _release_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is None:
            return
        if self._loop is not None:
            try:
                self._loop.remove_reader(ser.fileno())
                self._loop.remove_writer(ser.fileno())
            except (ValueError, RuntimeError, OSError):
                pass
        try:
            ser.close()
        except OSError:
            pass

    def _lost(self, why: str) -> None:
        """The device went away: close it, drop what was queued for it, and start re-opening it."""
        if self._ser is None or self._closed:
            return
        self.errors += 1
        self.disconnects += 1
        self.last_error = why
        self._release_port()
        self._out.clear()
        assert self._loop is not None
        self._reopen_task = self._loop.create_task(self._reopen())

    async def _reopen(self) -> None:
        while not self._closed:
            await asyncio.sleep(self.REOPEN_PERIOD_S)
            if self._closed:
                return
            try:
                self._open_port()
            except LinkError as exc:
                self.last_error = str(exc)
                continue
            self.reconnects += 1
            return

    def _readable(self) -> None:
        if self._ser is None:
            return
        try:
            data = os.read(self._ser.fileno(), self.READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lost(f"read: {exc}")
            return
        if not data:
            self._lost("read: end of file (device gone)")
            return
        self.on_data(data, None, None)

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        if self._ser is None:
            self.dropped += 1  # lost, re-opening: counted like a full buffer, never raised into a tick
            return
        if self._out:
            # a previous packet is still draining: queue whole packets, bounded, never block
            if len(self._out) + len(data) > self.MAX_PENDING_BYTES:
                self.dropped += 1
                return
            self._out += data
            return
        try:
            n = os.write(self._ser.fileno(), data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._lost(f"write: {exc}")
            return
        if n < len(data):
            # keep the rest so the packet is not cut in half on the wire
            self._out += data[n:]
            assert self._loop is not None
            self._loop.add_writer(self._ser.fileno(), self._writable)

    def _writable(self) -> None:
        if self._ser is None:
            return
        try:
            n = os.write(self._ser.fileno(), self._out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lost(f"write: {exc}")
            return
        del self._out[:n]
        if not self._out and self._loop is not None:
            self._loop.remove_writer(self._ser.fileno())

    def close(self) -> None:
        self._closed = True
        if self._reopen_task is not None:
            self._reopen_task.cancel()
            self._reopen_task = None
        self._release_port()


async def open_transport(url: LinkUrl, on_data: OnData, clock: Callable[[], float] = time.monotonic) -> Transport:
    """An open transport for ``url``; ``clock``: what a UDP datagram's arrival time is given on."""
    t: UdpTransport | SerialTransport
    t = SerialTransport(url, on_data) if url.scheme == "serial" else UdpTransport(url, on_data, clock)
    await t.open()
    return t
