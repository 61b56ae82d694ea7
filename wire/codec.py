"""Encoding, sequence numbers and validation at the Zenoh edge.

Every put carries ``application/protobuf;<full type name>`` as its encoding and the publisher's sequence
number as an 8-byte little-endian attachment (DESIGN.md section 3). Decoding checks the schema name,
parses, and checks that every float is finite; anything else raises :class:`Malformed`, which callers
count and drop.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import TypeVar

import zenoh
from google.protobuf.message import DecodeError, Message

_SEQ = struct.Struct("<Q")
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


def pack_seq(seq: int) -> bytes:
    return _SEQ.pack(seq)


def unpack_seq(attachment: zenoh.ZBytes | bytes | None) -> int | None:
    if attachment is None:
        return None
    raw = bytes(attachment) if not isinstance(attachment, bytes) else attachment
    if len(raw) != _SEQ.size:
        return None
    return _SEQ.unpack(raw)[0]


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


def decode_sample(msg_type: type[M], sample: zenoh.Sample) -> M:
    return decode(msg_type, sample.payload.to_bytes(), schema_of(sample.encoding))


@dataclass
class SeqPublisher:
    """A Zenoh publisher that stamps every put with its own sequence number (1, 2, 3, ...)."""

    publisher: zenoh.Publisher
    seq: int = 0

    def put(self, msg: Message) -> int:
        """Serialise and put ``msg``; if it has a ``header`` its ``seq`` is set. Returns the sequence number."""
        self.seq += 1
        if hasattr(msg, "header") and msg.DESCRIPTOR.fields_by_name.get("header") is not None:
            header = msg.header
            if header.DESCRIPTOR.fields_by_name.get("seq") is not None:
                header.seq = self.seq
        self.publisher.put(msg.SerializeToString(), attachment=_SEQ.pack(self.seq))
        return self.seq

    def undeclare(self) -> None:
        self.publisher.undeclare()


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
