"""Encoding, sequence numbers and validation at the Zenoh edge.

Every put carries ``application/protobuf;<full type name>`` as its encoding and a 16-byte little-endian
attachment: the publisher's sequence number (u64) and the message's sim stamp in ns (i64), so a recorder
stores both without decoding the payload (DESIGN.md section 3; an 8-byte attachment, the sequence number
alone, is read too). Decoding checks the schema name,
parses, and checks that every float is finite; anything else raises :class:`Malformed`, which callers
count and drop.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import zenoh
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message

_SEQ = struct.Struct("<Q")
_SEQ_STAMP = struct.Struct("<Qq")
M = TypeVar("M", bound=Message)


class Malformed(ValueError):
    """A received payload that is not a valid message of the expected type."""


def encoding_for(msg_type: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(msg_type.DESCRIPTOR.full_name)


def schema_of(encoding: zenoh.Encoding) -> str:
    """The schema name from an encoding such as ``application/protobuf;mavswarm.v1.Setpoint``."""
    text = str(encoding)
    _, _, schema = text.partition(";")
    return schema


def pack_seq(seq: int, stamp_ns: int | None = None) -> bytes:
    """The attachment of a put: ``seq`` alone, or ``seq`` and the sim stamp ``stamp_ns``."""
    return _SEQ.pack(seq) if stamp_ns is None else _SEQ_STAMP.pack(seq, stamp_ns)


def unpack_attachment(attachment: zenoh.ZBytes | bytes | None) -> tuple[int | None, int | None]:
    """(sequence number, sim stamp ns) from an attachment; None for what it does not hold."""
    if attachment is None:
        return None, None
    raw = attachment if isinstance(attachment, bytes) else attachment.to_bytes()
    if len(raw) == _SEQ_STAMP.size:
        seq, stamp = _SEQ_STAMP.unpack(raw)
        return seq, stamp
    if len(raw) == _SEQ.size:
        return _SEQ.unpack(raw)[0], None
    return None, None


def unpack_seq(attachment: zenoh.ZBytes | bytes | None) -> int | None:
    return unpack_attachment(attachment)[0]


def _all_finite(msg: Message) -> bool:
    for field, value in msg.ListFields():
        if field.type == field.TYPE_DOUBLE or field.type == field.TYPE_FLOAT:
            values = value if field.is_repeated else (value,)
            if not all(math.isfinite(v) for v in values):
                return False
        elif field.type == field.TYPE_MESSAGE:
            values = value if field.is_repeated else (value,)
            if not all(_all_finite(v) for v in values):
                return False
    return True


def decode(msg_type: type[M], payload: bytes, schema: str | None, *, check_finite: bool = True) -> M:
    """Parse ``payload`` as ``msg_type``; raise :class:`Malformed` on a wrong schema, bad bytes or (with
    ``check_finite``) non-finite floats. High-rate receivers that check their arrays with numpy pass False."""
    if schema is not None and schema != msg_type.DESCRIPTOR.full_name:
        raise Malformed(f"schema {schema!r} is not {msg_type.DESCRIPTOR.full_name}")
    msg = msg_type()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise Malformed(f"cannot parse {msg_type.DESCRIPTOR.full_name}: {exc}") from None
    if check_finite and not _all_finite(msg):
        raise Malformed(f"{msg_type.DESCRIPTOR.full_name} holds a non-finite number")
    return msg


def varint(n: int) -> bytes:
    """``n`` >= 0 as a protobuf varint (7 bits a byte, lowest first)."""
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


_FIXED = {t: np.dtype(d) for t, d in ((FieldDescriptor.TYPE_DOUBLE, "<f8"), (FieldDescriptor.TYPE_FLOAT, "<f4"),
                                       (FieldDescriptor.TYPE_FIXED32, "<u4"), (FieldDescriptor.TYPE_FIXED64, "<u8"),
                                       (FieldDescriptor.TYPE_SFIXED32, "<i4"), (FieldDescriptor.TYPE_SFIXED64, "<i8"))}
_ARRAY_FIELDS: dict[tuple[str, str], tuple[bytes, np.dtype]] = {}  # (message, field) -> (its packed tag, numpy dtype)


def extend_arrays(msg: Message, **arrays) -> None:
    """Append numpy arrays to repeated fixed-width fields of ``msg`` (double, float, fixed32/64, sfixed32/64), by
    name: their bytes in the field's width, merged in, instead of ``extend`` with a Python number an element. Each
    field is written as protobuf packs it (its tag, the bytes' length, the numbers little-endian; nothing for no
    numbers), and protobuf's parse of a concatenation is a merge, so a repeated field grows. Values beyond a
    field's range wrap. (A frame of 73 neighbours in 7.7 instead of 13.5 us, of 20 in 6.3 against 5.9.)"""
    parts = []
    for name, values in arrays.items():
        key = (msg.DESCRIPTOR.full_name, name)
        spec = _ARRAY_FIELDS.get(key)
        if spec is None:
            f = msg.DESCRIPTOR.fields_by_name[name]
            if not f.is_repeated or f.type not in _FIXED:
                raise TypeError(f"{key[0]}.{name}: not a repeated fixed-width number")
            spec = _ARRAY_FIELDS[key] = (varint((f.number << 3) | 2), _FIXED[f.type])
        raw = np.asarray(values, spec[1]).tobytes()  # (C order, whatever the layout)
        if raw:
            n = len(raw)
            parts += (spec[0], bytes((n,)) if n < 0x80 else varint(n), raw)
    if parts:
        msg.MergeFromString(b"".join(parts))


def decode_sample(msg_type: type[M], sample: zenoh.Sample) -> M:
    return decode(msg_type, sample.payload.to_bytes(), schema_of(sample.encoding))


@functools.cache
def _header_of(msg_type: type[Message]) -> tuple[bool, bool]:
    """(whether ``msg_type`` has a ``header``, whether that header has a ``seq``), looked up in its descriptor once
    (every put asked the descriptors again: 6.5 us of an agent's frame in flight, where each call runs cold)."""
    header = msg_type.DESCRIPTOR.fields_by_name.get("header")
    return header is not None, header is not None and "seq" in header.message_type.fields_by_name


@dataclass
class SeqPublisher:
    """A Zenoh publisher that stamps every put with its own sequence number (1, 2, 3, ...)."""

    publisher: zenoh.Publisher
    seq: int = 0
    shm_misses: int = 0

    def put(self, msg: Message | bytes, stamp_ns: int | None = None, shm=None) -> int:
        """Serialise and put ``msg``; if it has a ``header`` its ``seq`` is set and its stamp goes into the
        attachment (else ``stamp_ns``, for Foxglove types; ``msg`` may be such a message serialized already,
        bytes, or a bytearray the caller writes again: it is copied). With ``shm`` (a ``zenoh.shm.ShmProvider``) the
        bytes go in one of its buffers (a subscriber of the same host maps it instead of receiving a copy);
        when the pool has no room left they are put as usual (counted in ``shm_misses``). Returns the
        sequence number."""
        self.seq += 1
        if isinstance(msg, (bytes, bytearray)):
            data = msg
        else:
            has_header, has_seq = _header_of(type(msg))
            if has_header:
                header = msg.header
                if has_seq:
                    header.seq = self.seq
                if stamp_ns is None:
                    stamp_ns = header.stamp_ns
            data = msg.SerializeToString()
        if shm is not None:
            buf = shm_buffer(shm, data)
            if buf is not None:
                self.publisher.put(buf, attachment=pack_seq(self.seq, stamp_ns))
                return self.seq
            self.shm_misses += 1
        self.publisher.put(bytes(data) if isinstance(data, bytearray) else data, attachment=pack_seq(self.seq, stamp_ns))
        return self.seq

    def undeclare(self) -> None:
        self.publisher.undeclare()


def shm_buffer(provider, data: bytes):
    """``data`` in a buffer of ``provider`` (a ``zenoh.shm.ShmProvider``), or None when it has no room even
    after collecting what every receiver has let go (never blocks: a receiver that holds on cannot stall the
    sender)."""
    from zenoh import shm

    try:
        buf = provider.alloc(len(data), shm.GarbageCollect(shm.JustAlloc(), shm.Defragment()))
    except zenoh.ZError:
        return None
    buf[:] = data
    return buf


def declare(
    session: zenoh.Session,
    key: str,
    msg_type: type[Message],
    *,
    reliable: bool = True,
    realtime: bool = False,
) -> SeqPublisher:
    """Declare a publisher on ``key`` for ``msg_type``.

    ``reliable`` selects ``CongestionControl.BLOCK`` (what must arrive) instead of DROP; ``realtime``
    selects ``Priority.REAL_TIME`` (setpoints and sensor frames).
    """
    pub = session.declare_publisher(
        key,
        encoding=encoding_for(msg_type),
        congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
        express=realtime,
    )
    return SeqPublisher(pub)
