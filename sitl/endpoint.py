"""One MAVLink-over-UDP endpoint of an emulated vehicle: asyncio datagrams + the pymavlink codec.

pymavlink is used only as a codec: a `MAVLink` object per endpoint packs (and signs) what the
vehicle sends and decodes single packets; this module owns the socket and the framing. Each UDP
datagram is framed on its own (no parser state survives a datagram), so a truncated or hostile
datagram cannot corrupt the next one. Everything that is dropped is counted:

    rx_datagrams, rx_packets, rx_bad_crc, rx_malformed, rx_truncated, rx_garbage,
    rx_unknown_msgid, rx_unsigned_rejected, rx_bad_signature, rx_own_sysid,
    tx_packets, tx_errors, tx_dropped

Port scheme (PX4 SITL): in ``connect`` mode the endpoint binds an ephemeral port on 127.0.0.1
and sends to ``target`` (udp 14540 + instance), and also answers every peer that talks to it.
In ``listen`` mode it binds a known port and only answers peers.
"""

from __future__ import annotations

import asyncio
import hashlib
import ipaddress
import socket
import struct
import time
from collections import Counter, OrderedDict
from typing import Any, Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.wire import packer_for

Addr = tuple[str, int]
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1

MAX_PEERS = 8
PEER_TIMEOUT_S = 10.0
# asyncio buffers datagrams it cannot send at once without bound; past this we drop and count.
MAX_TX_BUFFER_BYTES = 256 * 1024
# telemetry frames of one tick share a datagram up to this size (below the loopback and Ethernet MTU)
DATAGRAM_BYTES = 1400
# Unsigned messages a signing vehicle still accepts (ArduPilot accepts RADIO_STATUS unsigned).
ALLOWED_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01, the MAVLink 2 signing timestamp origin (units of 10 us)


class LoopbackOnlyError(ValueError):
    """A bind or target address outside 127.0.0.0/8 without allow_non_loopback."""


def check_loopback(host: str, allow_non_loopback: bool, what: str) -> str:
    """The host as an IP literal; 'localhost' means 127.0.0.1. Refuses anything else off loopback."""
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise LoopbackOnlyError(f"{what} {host!r}: give an IP address (e.g. 127.0.0.1)") from None
    if not ip.is_loopback and not allow_non_loopback:
        raise LoopbackOnlyError(
            f"{what} {host} is not a loopback address; the emulator stays on 127.0.0.1 unless "
            "allow_non_loopback=True (--allow-non-loopback) is given")
    return host


def free_loopback_port(sock_type: int = socket.SOCK_DGRAM) -> int:
    """A UDP (default) or TCP (``socket.SOCK_STREAM``) port on 127.0.0.1 that was free a moment ago
    (bind 0, read back, release): for endpoints that must be named before they are bound, e.g. a Zenoh
    listen endpoint, or a client port the emulator sends to."""
    with socket.socket(socket.AF_INET, sock_type) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def signing_timestamp_now() -> int:
    return int((time.time() - _SIGNING_EPOCH_S) * 100_000)


class MavlinkEndpoint(asyncio.DatagramProtocol):
    """UDP endpoint: frames datagrams, decodes packets, hands messages to ``on_message(msg, addr)``."""

    def __init__(self, system_id: int, on_message: Callable[[Any, Addr], None], counters: Counter[str],
                 *, signing_key: bytes | None = None, link_id: int = 0,
                 on_error: Callable[[str, Exception], None] | None = None,
                 on_reject: Callable[[str, int, Addr], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.system_id = system_id
        self.on_message = on_message
        self.counters = counters
        self.on_error = on_error
        self.on_reject = on_reject
        #: called with the address of a peer whose first valid message just arrived (the vehicle greets it)
        self.on_new_peer: Callable[[Addr], None] | None = None
        self.clock = clock
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.signing_key = signing_key
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError(f"signing key must be 32 bytes, got {len(signing_key)}")
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
            self.mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in ALLOWED_UNSIGNED
        self.transport: asyncio.DatagramTransport | None = None
        self.target: Addr | None = None
        self.peers: OrderedDict[Addr, float] = OrderedDict()
        self.local_addr: Addr | None = None
        # Fault injection: while True the radio is "out of range": every datagram in either direction is
        # lost (counted as rx_link_down / tx_link_down). Outgoing packets still take a sequence number, so
        # the receiver sees the gap as packet loss, as it would on a real link.
        self.link_down = False

    # -- lifecycle ------------------------------------------------------------------------------
    async def open(self, host: str, port: int, target: Addr | None, allow_non_loopback: bool = False) -> Addr:
        host = check_loopback(host, allow_non_loopback, "bind address")
        if target is not None:
            target = (check_loopback(target[0], allow_non_loopback, "target address"), int(target[1]))
        self.target = target
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=(host, port))
        assert self.transport is not None
        sockname = self.transport.get_extra_info("sockname")
        self.local_addr = (sockname[0], sockname[1])
        return self.local_addr

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on loopback when nobody listens at the target yet: normal.
        self.counters["tx_errors"] += 1

    # -- receive --------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Addr) -> None:
        if self.link_down:
            self.counters["rx_link_down"] += 1
            return
        self.counters["rx_datagrams"] += 1
        try:
            self._frame(data, addr)
        except Exception as exc:  # never let one datagram kill the loop; count and report
            self.counters["rx_handler_errors"] += 1
            if self.on_error is not None:
                self.on_error("datagram", exc)

    def _frame(self, data: bytes, addr: Addr) -> None:
        i, n = 0, len(data)
        garbage = False
        while i < n:
            magic = data[i]
            if magic == mavlink.PROTOCOL_MARKER_V2:
                if n - i < 12:
                    self.counters["rx_truncated"] += 1
                    return
                plen, incompat = data[i + 1], data[i + 2]
                total = 12 + plen + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if incompat & mavlink.MAVLINK_IFLAG_SIGNED else 0)
                if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
                    self.counters["rx_malformed"] += 1
                    i += 1  # unknown incompat flag: resynchronise byte by byte
                    continue
            elif magic == mavlink.PROTOCOL_MARKER_V1:
                if n - i < 8:
                    self.counters["rx_truncated"] += 1
                    return
                total = 8 + data[i + 1]
                incompat = 0
            else:
                if not garbage:
                    self.counters["rx_garbage"] += 1
                    garbage = True
                i += 1
                continue
            if i + total > n:
                self.counters["rx_truncated"] += 1
                return
            self._decode(data[i:i + total], incompat, addr)
            i += total

    def _decode(self, packet: bytes, incompat: int, addr: Addr) -> None:
        if self.signing_key is not None and incompat & mavlink.MAVLINK_IFLAG_SIGNED and not self._signature_ok(packet):
            # checked before pymavlink sees it: pymavlink records a stream's timestamp before it
            # compares the signature, so one forged packet with a future timestamp would lock the
            # real sender out (every later packet "too old")
            self.counters["rx_bad_signature"] += 1
            self._reject("bad_signature", packet, addr)
            return
        try:
            msg = self.mav.decode(bytearray(packet))
        except mavlink.MAVError as exc:
            text = str(exc.message if hasattr(exc, "message") else exc)
            if "CRC" in text:
                self.counters["rx_bad_crc"] += 1
            elif "signature" in text:
                kind = "bad_signature" if incompat & mavlink.MAVLINK_IFLAG_SIGNED else "unsigned"
                self.counters["rx_bad_signature" if kind == "bad_signature" else "rx_unsigned_rejected"] += 1
                self._reject(kind, packet, addr)
            else:
                self.counters["rx_malformed"] += 1
            return
        except (struct.error, ValueError, TypeError, IndexError, UnicodeError):
            self.counters["rx_malformed"] += 1
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.counters["rx_unknown_msgid"] += 1
            return
        self.counters["rx_packets"] += 1
        src = msg.get_srcSystem()
        if src == self.system_id and msg.get_srcComponent() == COMPONENT_ID:
            self.counters["rx_own_sysid"] += 1  # our own echo, or another vehicle with our ids
            return
        new_peer = addr not in self.peers and addr != self.target
        self._note_peer(addr)
        self.on_message(msg, addr)
        if new_peer and self.on_new_peer is not None:
            self.on_new_peer(addr)

    def _signature_ok(self, packet: bytes) -> bool:
        assert self.signing_key is not None
        return hashlib.sha256(self.signing_key + packet[:-6]).digest()[:6] == packet[-6:]

    def _reject(self, kind: str, packet: bytes, addr: Addr) -> None:
        self._note_peer(addr)
        if self.on_reject is not None:
            msg_id = packet[7] | (packet[8] << 8) | (packet[9] << 16) if packet[0] == 0xFD else packet[5]
            self.on_reject(kind, msg_id, addr)

    def _note_peer(self, addr: Addr) -> None:
        now = self.clock()
        self.peers[addr] = now
        self.peers.move_to_end(addr)
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    # -- send -----------------------------------------------------------------------------------
    def destinations(self) -> list[Addr]:
        now = self.clock()
        for addr, seen in list(self.peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self.peers[addr]
        out = [self.target] if self.target is not None else []
        out.extend(a for a in self.peers if a != self.target)
        return out

    def pack(self, msg: Any) -> bytes:
        if self.signing_key is not None:
            # the signing timestamp must not lag real time (receivers reject stale new streams)
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send_fields(self, messages: Sequence[tuple[Any, Sequence[Any]]], dests: list[Addr],
                    on_error: Callable[[Any, Exception], None] | None = None) -> None:
        """Send messages given as (class, constructor-order values) to ``dests``: framed by `sitl.wire`
        without a message object on an unsigned link (through pymavlink when signing), and several
        frames to one datagram up to ``DATAGRAM_BYTES``, as PX4 fills its UDP buffer per loop."""
        if self.transport is None or not dests or not messages:
            return
        chunk: list[bytes] = []
        size = 0
        for cls, values in messages:
            try:
                if self.signing_key is not None:
                    buf = self.pack(cls(*values))
                else:
                    buf = packer_for(cls).frame(values, self.mav.seq, self.system_id, COMPONENT_ID)
                    self.mav.seq = (self.mav.seq + 1) % 256
            except (struct.error, TypeError, ValueError, OverflowError, IndexError) as exc:
                # a value the field cannot carry: this message is lost (reported), the others go out
                if on_error is None:
                    raise
                on_error(cls, exc)
                continue
            if size + len(buf) > DATAGRAM_BYTES and chunk:
                self._sendto(b"".join(chunk), dests, len(chunk))
                chunk, size = [], 0
            chunk.append(buf)
            size += len(buf)
        if chunk:
            self._sendto(b"".join(chunk), dests, len(chunk))

    def send(self, msg: Any, addr: Addr | None = None) -> None:
        """Send to one address, or to the target and every live peer."""
        if self.transport is None:
            return
        dests = [addr] if addr is not None else self.destinations()
        if not dests:
            return
        self._sendto(self.pack(msg), dests)

    def send_raw(self, buf: bytes) -> None:
        """Bytes as they are (a corrupt frame, noise on the wire) to the target and every live peer: fault
        injection."""
        if self.transport is not None and self.destinations():
            self._sendto(bytes(buf), self.destinations())

    def _sendto(self, buf: bytes, dests: list[Addr], packets: int = 1) -> None:
        assert self.transport is not None
        if self.link_down:
            self.counters["tx_link_down"] += len(dests) * packets
            return
        for dest in dests:
            if self.transport.get_write_buffer_size() > MAX_TX_BUFFER_BYTES:
                self.counters["tx_dropped"] += packets
                continue
            try:
                self.transport.sendto(buf, dest)
                self.counters["tx_packets"] += packets
                self.counters["tx_datagrams"] += 1
            except OSError:
                self.counters["tx_errors"] += 1
