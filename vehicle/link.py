"""What the bridge reads of its MAVLink link, and from whom.

A companion computer's UDP port is open to anyone on its network, and MAVLink without signing (PX4's and
ArduPilot's default) authenticates nothing. So, on a UDP link:

- **each datagram is parsed on its own.** pymavlink's parser keeps a partial frame across reads: a hostile
  datagram holding the start of a frame swallowed the genuine message after it (7 of 20 heartbeats decoded
  after one 10-byte fragment). A datagram's trailing fragment is dropped with it and counted.
- **the link locks onto the autopilot it first heard** (the address whose datagram carried the first
  autopilot heartbeat of the bridge's system id): from then on datagrams from any other address are counted
  and dropped unread, and the bridge writes only to that address (pymavlink's UDP server writes to every
  address that ever wrote to it). A spoofed heartbeat with the vehicle's own system id from elsewhere is
  never seen.

Serial and TCP links are one peer by construction: they are read as the stream they are. Signing
(``--signing-key``) is still what authenticates the autopilot; this keeps an unsigned link flying through
hostile traffic.
"""

from __future__ import annotations

import errno
import time

from pymavlink import mavutil

from mavswarm.wire.mavlink import mav2

UDP_MAX = 65535


class LinkInput:
    def __init__(self, conn):
        self.conn = conn
        self.udp = isinstance(conn, mavutil.mavudp)
        self.peer: tuple | None = None  # the autopilot's address, once locked
        self.foreign = 0  # datagrams from another address, after the lock
        self.fragments = 0  # datagrams that ended in part of a frame (dropped with them)

    def read(self) -> tuple[list, tuple | None] | None:
        """The messages of one datagram (UDP) or of what the stream has (serial, TCP) and where they came
        from; ([], addr) for a datagram not read; None when there is nothing more now."""
        conn = self.conn
        if not self.udp:
            data = conn.recv(4096)
            if not data:
                return None
            return conn.mav.parse_buffer(data) or [], None
        try:
            data, addr = conn.port.recvfrom(UDP_MAX)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return None
            raise
        if self.peer is not None and addr != self.peer:
            self.foreign += 1
            return [], addr
        if self.peer is None:  # as pymavlink's recv does: answer whoever writes, until the lock
            if conn.udp_server:
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            elif conn.broadcast:
                conn.last_address = addr
        mav = conn.mav
        msgs = mav.parse_buffer(data) or []
        if mav.buf_len() > 0:  # a frame cut off at the datagram's end: never completed by the next one
            self.fragments += 1
            mav.buf = bytearray()
            mav.buf_index = 0
        return msgs, addr

    def lock(self, addr: tuple) -> None:
        """Hear and answer only ``addr`` from now on."""
        self.peer = addr
        conn = self.conn
        if conn.udp_server:
            conn.clients = {addr}
            conn.clients_last_alive = {addr: time.time()}
        elif conn.broadcast or conn.last_address:
            conn.last_address = addr


def drain(link: LinkInput, bridge, now: float) -> int:
    """Hands everything the link has now to ``bridge`` (a vehicle.bridge.Bridge) and returns the number of
    messages; locks the link to the address that brought the bridge its autopilot's first heartbeat."""
    n = 0
    while True:
        foreign, fragments = link.foreign, link.fragments
        got = link.read()
        # a datagram from elsewhere counts as foreign, a cut-off frame as malformed, like the messages
        bridge.counters.foreign += link.foreign - foreign
        bridge.counters.malformed += link.fragments - fragments
        if got is None:
            return n
        msgs, addr = got
        for m in msgs:
            bridge.on_mavlink(m, now)
        n += len(msgs)
        if link.udp and link.peer is None and addr is not None and bridge.sysid is not None and any(
                m.get_type() == "HEARTBEAT" and m.get_srcSystem() == bridge.sysid
                and m.get_srcComponent() == mav2.MAV_COMP_ID_AUTOPILOT1 for m in msgs):
            link.lock(addr)
            bridge.heard_from(f"{addr[0]}:{addr[1]}")
