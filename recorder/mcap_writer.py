"""Writing Zenoh traffic to MCAP: one channel per key, the bytes as they came, schemas embedded.

``RunWriter`` is a context manager. Each file is written as ``<name>.active`` and renamed to ``<name>``
when it is closed, so a file without the suffix is always complete and indexed. Every protobuf schema named
in a sample's encoding is embedded as a FileDescriptorSet (mavswarm's own types and Foxglove's), so any
MCAP reader decodes the file without mavswarm. Liveliness tokens are recorded on a channel named after the
token, as JSON ``{"alive": true|false}``.

With ``split_bytes`` or ``split_s`` the recording rolls over to ``<stem>_0.mcap``, ``<stem>_1.mcap``, ...
(the rosbag2 naming); every file holds the run metadata, the attachments and the schemas it needs, and the
per-key counts of its own span.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import tempfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import foxglove_schemas_protobuf.CameraCalibration_pb2  # (registers the Foxglove types we carry)
import foxglove_schemas_protobuf.CompressedImage_pb2
import foxglove_schemas_protobuf.FrameTransforms_pb2
import foxglove_schemas_protobuf.PosesInFrame_pb2
import foxglove_schemas_protobuf.RawImage_pb2
import foxglove_schemas_protobuf.SceneUpdate_pb2  # noqa: F401
from google.protobuf import descriptor_pool, message_factory
from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from mavswarm import __version__
from mavswarm.scenario import COMPRESSIONS
from mavswarm.wire import pb  # noqa: F401  (registers mavswarm.v1 types)

PROFILE = "mavswarm"
_COMPRESSION = {name: CompressionType[name.upper()] for name in COMPRESSIONS}  # MCAP's names, mcap's members
CUT_METADATA = "mavswarm.cut"  # a recording stopped before the run ended (a full disk): why, and where
LIVELINESS_SCHEMA = "mavswarm.Liveliness"
_LIVELINESS_JSONSCHEMA = json.dumps({
    "title": LIVELINESS_SCHEMA, "type": "object",
    "properties": {"alive": {"type": "boolean", "description": "the token was declared (true) or undeclared"}},
}).encode()


log = logging.getLogger(__name__)


class SpooledChunkIndexes:
    """The chunk indexes of an MCAP file being written, kept in an unlinked file beside it until the summary.

    ``mcap``'s writer keeps one ``ChunkIndex`` per chunk in memory until the file closes, each with a dict of
    every channel's message-index offset: about 8 KiB a chunk at 100 channels, a chunk every ``FLUSH_S`` —
    60 MB an hour. This takes the writer's list's place: each index is written out as its record when the
    chunk ends, and read back one record at a time while the summary is written, so the file comes out
    byte for byte as the writer would have made it (tests/test_recording.py)."""

    def __init__(self, folder: Path):
        self._f = tempfile.TemporaryFile(dir=folder, prefix=".chunk-indexes-")
        self._n = 0

    def append(self, index: ChunkIndex) -> None:
        b = RecordBuilder()
        index.write(b)
        self._f.write(b.end())
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        self._f.flush()
        self._f.seek(0)
        try:
            for _ in range(self._n):
                head = self._f.read(9)  # opcode, length
                yield _Record(head + self._f.read(struct.unpack_from("<Q", head, 1)[0]))
        finally:
            self._f.seek(0, os.SEEK_END)

    def close(self) -> None:
        self._f.close()


class _Record:
    """One record as written: ``write`` puts its bytes into the summary."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


_CHUNK_INDEXES = "_Writer__chunk_indices"  # mcap.writer.Writer's list (tests/test_recording.py holds us to it)


def spool_chunk_indexes(writer: Writer, folder: Path) -> SpooledChunkIndexes | None:
    """Give ``writer`` a spool for its chunk indexes; None (and a warning) where its ``mcap`` version keeps
    them otherwise — the recording is as good, its memory only grows by a chunk index per flush."""
    if getattr(writer, _CHUNK_INDEXES, None) != []:
        log.warning("mcap %s keeps its chunk indexes otherwise: they stay in memory until the file closes",
                    getattr(__import__("mcap"), "__version__", "?"))
        return None
    spool = SpooledChunkIndexes(folder)
    setattr(writer, _CHUNK_INDEXES, spool)
    return spool


@lru_cache(maxsize=256)
def schema_data(schema: str) -> tuple[str, bytes] | None:
    """(schema encoding, schema bytes) for a sample whose encoding names ``schema``: the liveliness tokens' JSON
    schema, a protobuf type's FileDescriptorSet (mavswarm's own or Foxglove's), or None for a type unknown
    here (its bytes travel without a schema). What the recording and the live view both embed."""
    if schema == LIVELINESS_SCHEMA:
        return "jsonschema", _LIVELINESS_JSONSCHEMA
    cls = message_class(schema) if schema else None
    return None if cls is None else ("protobuf", build_file_descriptor_set(cls).SerializeToString())


def message_encoding(schema: str) -> str:
    """The MCAP / Foxglove message encoding of a sample whose encoding names ``schema``."""
    return "json" if schema == LIVELINESS_SCHEMA else ("protobuf" if schema_data(schema) else "")


@lru_cache(maxsize=256)
def message_class(schema: str) -> Any | None:
    """The protobuf class registered under ``schema`` (a full type name), or None (looked up once per name:
    the observer asks for every message)."""
    try:
        desc = descriptor_pool.Default().FindMessageTypeByName(schema)
    except KeyError:
        return None
    return message_factory.GetMessageClass(desc)


@dataclass
class KeyCounts:
    """What one key brought: messages written, dropped by the recorder's own queue, missing upstream."""

    received: int = 0
    dropped: int = 0
    gaps: int = 0  # messages missing by the publisher's sequence numbers (lost before the recorder)
    last_seq: int | None = None
    duplicates: int = 0  # samples whose sequence number had come already (a second route, a re-delivery): written

    def text(self) -> str:
        return (f"received={self.received} dropped={self.dropped} gaps={self.gaps} last_seq={self.last_seq} "
                f"duplicates={self.duplicates}")


REORDER_WINDOW = 4096  # a sample this far behind the newest is a publisher that started again, not a late one


def missing(last_seq: int | None, seq: int) -> int:
    """How many sequence numbers lie between the last one seen and ``seq`` (0 for the first, a repeat or a
    restart): messages lost before they reached the recorder."""
    return seq - last_seq - 1 if last_seq is not None and seq > last_seq + 1 else 0


def cut_of(meta: dict[str, str] | None) -> dict | None:
    """A ``mavswarm.cut`` record as metrics.json's ``recording_cut``: the sim time of the last message
    recorded [s] and the recorder's reason (None for a whole recording)."""
    if meta is None:
        return None
    stamp = int(meta.get("stamp_ns", "-1"))
    return {"at_s": round(stamp * 1e-9, 3) if stamp >= 0 else None, "reason": meta.get("reason", "")}


def parse_counts(text: str) -> dict[str, int | None]:
    """The fields of a ``mavswarm.counts`` metadata value."""
    out: dict[str, int | None] = {}
    for item in text.split():
        k, _, v = item.partition("=")
        out[k] = None if v == "None" else int(v)
    return out


def split_names(path: Path, index: int) -> Path:
    return path.with_name(f"{path.stem}_{index}{path.suffix}")


@dataclass
class RunWriter:
    """One recording, possibly split over several files; ``write`` takes each sample as it came."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, bytes, str, int]] = field(default_factory=list)
    split_bytes: int | None = None
    split_s: float | None = None
    chunk_size: int = 1 << 20
    compression: str = "zstd"  # the chunks': "zstd", "lz4" or "none" (COMPRESSIONS)
    files: list[Path] = field(default_factory=list)
    totals: dict[str, KeyCounts] = field(default_factory=dict)
    last_stamp_ns: int = -1  # the newest sim stamp written (where a cut recording ends, in sim time)
    cut_record: dict[str, str] | None = None  # the mavswarm.cut record, once cut

    def __post_init__(self) -> None:
        if self.compression not in _COMPRESSION:
            raise ValueError(f"compression {self.compression!r}: allowed {', '.join(COMPRESSIONS)}")
        self.path = Path(self.path)
        self._index = 0
        self._f = None
        self._open()

    # ---- files ---------------------------------------------------------------------------------

    @property
    def split(self) -> bool:
        return self.split_bytes is not None or self.split_s is not None

    @property
    def current(self) -> Path:
        return split_names(self.path, self._index) if self.split else self.path

    @property
    def active(self) -> Path:
        return self.current.with_name(self.current.name + ".active")

    def _open(self) -> None:
        if self.current.exists():  # never truncate what an earlier writer finished
            raise FileExistsError(f"{self.current} exists; choose another name")
        self._f = open(self.active, "xb")  # ... nor what a killed one left (mavswarm recover reads it)
        self._w = Writer(self._f, chunk_size=self.chunk_size, compression=_COMPRESSION[self.compression])
        self._spool = spool_chunk_indexes(self._w, self.active.parent)
        self._w.start(profile=PROFILE, library=f"mavswarm {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, KeyCounts] = {}
        self._first_log: int | None = None
        for name, data in self.metadata.items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        for name, data, media, t in self.attachments:
            self._w.add_attachment(create_time=t, log_time=t, name=name, media_type=media, data=data)

    def _close_file(self) -> None:
        self._w.add_metadata("mavswarm.counts", {k: c.text() for k, c in sorted(self.counts.items())})
        self._w.finish()
        if self._spool is not None:
            self._spool.close()
        self._f.close()
        os.replace(self.active, self.current)
        self.files.append(self.current)

    def _maybe_split(self, log_time_ns: int) -> None:
        if self._first_log is None:
            self._first_log = log_time_ns
            return
        by_size = self.split_bytes is not None and self._f.tell() >= self.split_bytes
        by_time = self.split_s is not None and log_time_ns - self._first_log >= self.split_s * 1e9
        if by_size or by_time:
            self._close_file()
            self._index += 1
            self._open()
            self._first_log = log_time_ns

    # ---- records -------------------------------------------------------------------------------

    def _schema_id(self, schema: str) -> int:
        if schema not in self._schemas:
            found = schema_data(schema)
            # an unknown type: stored as raw bytes without a schema (0)
            self._schemas[schema] = self._w.register_schema(schema, *found) if found else 0
        return self._schemas[schema]

    def _channel(self, key: str, schema: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            sid = self._schema_id(schema)
            ch = self._channels[key] = self._w.register_channel(key, message_encoding(schema), sid, {"schema": schema})
        return ch

    def _counts(self, key: str) -> tuple[KeyCounts, KeyCounts]:
        """This file's counts of ``key`` and the recording's."""
        c = self.counts.get(key)
        if c is None:
            c = self.counts[key] = KeyCounts()
        t = self.totals.get(key)
        if t is None:
            t = self.totals[key] = KeyCounts()
        return c, t

    def write(self, key: str, payload: bytes, schema: str, log_time_ns: int, seq: int | None,
              stamp_ns: int | None) -> None:
        """One sample: ``payload`` as it came on ``key``, its encoding's ``schema`` name, sequence number and
        sim stamp (``publish_time``; the arrival time where the publisher sent none)."""
        if self.split:
            self._maybe_split(log_time_ns)
        ch = self._channel(key, schema)
        for c in self._counts(key):
            c.received += 1
            if seq is not None and (c.last_seq is None or seq > c.last_seq or seq <= c.last_seq - REORDER_WINDOW):
                c.last_seq = seq  # the newest (a late or repeated sample does not move it; a restart does)
        if stamp_ns is not None and stamp_ns >= 0 and stamp_ns > self.last_stamp_ns:
            self.last_stamp_ns = stamp_ns
        self._w.add_message(ch, log_time=log_time_ns, data=payload,
                            publish_time=log_time_ns if stamp_ns is None or stamp_ns < 0 else stamp_ns,
                            sequence=(seq or 0) & 0xFFFFFFFF)

    def liveliness(self, key: str, alive: bool, log_time_ns: int) -> None:
        if self.split:
            self._maybe_split(log_time_ns)
        ch = self._channel(key, LIVELINESS_SCHEMA)
        for c in self._counts(key):
            c.received += 1
        self._w.add_message(ch, log_time=log_time_ns, data=b'{"alive": true}' if alive else b'{"alive": false}',
                            publish_time=log_time_ns, sequence=0)

    def account(self, key: str, dropped: int = 0, gaps: int = 0, duplicates: int = 0) -> None:
        """``dropped`` samples of ``key`` the recorder's own queue could not hold, ``gaps`` that never reached it
        (by the sequence numbers; negative: a late sample filled a gap counted before) and ``duplicates``,
        counted since the last call."""
        for c in self._counts(key):
            c.dropped += dropped
            c.gaps = max(0, c.gaps + gaps)
            c.duplicates += duplicates

    def flush(self) -> None:
        """Close the chunk in progress and push it to the disk: a killed writer loses at most what came since."""
        self._w.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is None or self._f.closed:
            return
        self._close_file()

    def cut(self, reason: str, log_time_ns: int) -> None:
        """Stop here, for ``reason``: the file ends with a ``mavswarm.cut`` record saying why and where (sim
        time of the newest message, arrival time), then closes complete and indexed."""
        self.cut_record = {"reason": reason, "stamp_ns": str(self.last_stamp_ns), "log_time_ns": str(log_time_ns)}
        self._w.add_metadata(CUT_METADATA, self.cut_record)
        self.close()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
