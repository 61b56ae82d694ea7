"""Writing Zenoh traffic to MCAP: one channel per key, the bytes as they came, schemas embedded.

``RunWriter`` is a context manager: it writes to ``<path>.active`` and renames to ``<path>`` when closed,
so a file without the suffix is always complete and indexed. Every protobuf schema named in a sample's
encoding is embedded as a FileDescriptorSet (mavswarm's own types and Foxglove's), so any MCAP reader can
decode the file without mavswarm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pool, message_factory
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

import foxglove_schemas_protobuf.FrameTransforms_pb2  # noqa: F401  (registers the Foxglove types we carry)
import foxglove_schemas_protobuf.PosesInFrame_pb2  # noqa: F401
import foxglove_schemas_protobuf.SceneUpdate_pb2  # noqa: F401
from mavswarm import __version__
from wire import pb  # noqa: F401  (registers mavswarm.v1 types)

PROFILE = "mavswarm"


def message_class(schema: str) -> Any | None:
    """The protobuf class registered under ``schema`` (a full type name), or None."""
    try:
        desc = descriptor_pool.Default().FindMessageTypeByName(schema)
    except KeyError:
        return None
    return message_factory.GetMessageClass(desc)


def stamp_ns(msg: Any) -> int | None:
    """The sim time a message carries: our Header, or a Foxglove timestamp."""
    fields = msg.DESCRIPTOR.fields_by_name
    if "header" in fields:
        return int(msg.header.stamp_ns)
    if "timestamp" in fields:
        return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    for name in ("transforms", "entities"):
        if name in fields and len(getattr(msg, name)):
            ts = getattr(msg, name)[0].timestamp
            return ts.seconds * 1_000_000_000 + ts.nanos
    return None


@dataclass
class KeyCounts:
    received: int = 0
    gaps: int = 0  # messages missing by the publisher's sequence numbers
    last_seq: int | None = None

    def see(self, seq: int | None) -> None:
        self.received += 1
        if seq is not None:
            if self.last_seq is not None and seq > self.last_seq + 1:
                self.gaps += seq - self.last_seq - 1
            self.last_seq = seq


@dataclass
class RunWriter:
    path: Path
    chunk_size: int = 1 << 20
    counts: dict[str, KeyCounts] = field(default_factory=dict)
    undecodable: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.active = self.path.with_name(self.path.name + ".active")
        self._f = open(self.active, "wb")
        self._w = Writer(self._f, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=f"mavswarm {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _schema_id(self, schema: str) -> int:
        if schema not in self._schemas:
            cls = message_class(schema) if schema else None
            if cls is None:
                self._schemas[schema] = 0  # no schema: raw bytes
            else:
                fds = build_file_descriptor_set(cls)
                self._schemas[schema] = self._w.register_schema(schema, "protobuf", fds.SerializeToString())
        return self._schemas[schema]

    def write(self, key: str, payload: bytes, schema: str, log_time_ns: int, seq: int | None) -> None:
        """One sample: ``payload`` as it came on ``key``, its encoding's ``schema`` name and sequence number."""
        if key not in self._channels:
            sid = self._schema_id(schema)
            self._channels[key] = self._w.register_channel(key, "protobuf" if sid else "", sid, {"schema": schema})
        cls = message_class(schema) if schema else None
        publish = log_time_ns
        if cls is not None:
            try:
                stamp = stamp_ns(cls.FromString(payload))
                publish = stamp if stamp is not None else log_time_ns
            except Exception:  # a malformed sample is recorded as it came, stamped on arrival
                self.undecodable += 1
        counts = self.counts.setdefault(key, KeyCounts())
        counts.see(seq)
        self._w.add_message(self._channels[key], log_time=log_time_ns, data=payload, publish_time=publish,
                            sequence=(seq or 0) & 0xFFFFFFFF)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in data.items()})

    def attachment(self, name: str, data: bytes, media_type: str, time_ns: int) -> None:
        self._w.add_attachment(create_time=time_ns, log_time=time_ns, name=name, media_type=media_type, data=data)

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file: a killed writer loses at most what came since."""
        self._w.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f.closed:
            return
        self.metadata("mavswarm.counts", {k: f"received={c.received} gaps={c.gaps} last_seq={c.last_seq}"
                                          for k, c in sorted(self.counts.items())})
        self._w.finish()
        self._f.close()
        os.replace(self.active, self.path)
