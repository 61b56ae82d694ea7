"""Reading recordings back: one file or a split recording, in log-time order, decoded with the schemas the
file itself carries (so what we read is what any third-party MCAP reader would read)."""

from __future__ import annotations

import heapq
import os
import struct
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.descriptor_pool import DescriptorPool
from google.protobuf.message_factory import GetMessageClass
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema

from mavswarm.recorder.mcap_writer import split_names
from mavswarm.recorder.recover import MAGIC


class RecordingError(Exception):
    """A file that cannot be read as a finalised MCAP recording; the message says what to do."""


def classes_from_schema(schema: Schema) -> dict[str, type]:
    """Every message class (nested ones too) in a protobuf schema record's FileDescriptorSet."""
    fds = FileDescriptorSet.FromString(schema.data)
    pool = DescriptorPool()
    by_name = {fd.name: fd for fd in fds.file}
    added: set[str] = set()

    def add(name: str) -> None:
        if name in added or name not in by_name:
            return
        added.add(name)
        for dep in by_name[name].dependency:
            add(dep)
        pool.Add(by_name[name])

    for name in list(by_name):
        add(name)
    out: dict[str, type] = {}
    for fd in fds.file:
        stack = [pool.FindMessageTypeByName(f"{fd.package}.{m.name}" if fd.package else m.name) for m in fd.message_type]
        while stack:
            d = stack.pop()
            out[d.full_name] = GetMessageClass(d)
            stack.extend(d.nested_types)
    return out


@dataclass
class FileSchemas:
    """Schema name -> message class, built from the recording's own schema records."""

    schemas: dict[str, Schema] = field(default_factory=dict)
    _classes: dict[str, type | None] = field(default_factory=dict)

    def add(self, schema: Schema | None) -> None:
        if schema is not None and schema.encoding == "protobuf" and schema.name not in self.schemas:
            self.schemas[schema.name] = schema

    def __call__(self, name: str) -> type | None:
        if name not in self._classes:
            schema = self.schemas.get(name)
            try:
                self._classes[name] = None if schema is None else classes_from_schema(schema).get(name)
            except Exception:  # a schema record that does not parse: its messages count as malformed
                self._classes[name] = None
        return self._classes[name]


@dataclass
class Recording:
    """A recording's files (one, or the parts of a split recording in order) and what they say of the run."""

    paths: list[Path]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    schemas: FileSchemas = field(default_factory=FileSchemas)
    start_ns: int | None = None
    end_ns: int | None = None
    message_count: int = 0
    topics: dict[str, int] = field(default_factory=dict)  # topic -> messages

    @classmethod
    def open(cls, paths: list[Path]) -> Recording:
        rec = cls([Path(p) for p in paths])
        for p in rec.paths:
            with _reader(p) as (f, reader):
                # a finalised file ends with the magic; a killed writer's does not (the reader would
                # wander through it looking for a footer)
                finished = False
                if os.fstat(f.fileno()).st_size >= 2 * len(MAGIC):
                    f.seek(-len(MAGIC), os.SEEK_END)
                    finished = f.read(len(MAGIC)) == MAGIC
                try:
                    summary = reader.get_summary() if finished else None
                except (McapError, OSError, ValueError, EOFError, struct.error):
                    summary = None
                if summary is None or summary.statistics is None:
                    raise RecordingError(f"{p}: not a finalised MCAP (no summary); run `mavswarm recover {p}` first")
                st = summary.statistics
                if st.message_count:
                    rec.start_ns = st.message_start_time if rec.start_ns is None else min(rec.start_ns, st.message_start_time)
                    rec.end_ns = st.message_end_time if rec.end_ns is None else max(rec.end_ns, st.message_end_time)
                rec.message_count += st.message_count
                for cid, n in st.channel_message_counts.items():
                    ch = summary.channels.get(cid)
                    if ch is not None:
                        rec.topics[ch.topic] = rec.topics.get(ch.topic, 0) + n
                for s in summary.schemas.values():
                    rec.schemas.add(s)
                try:
                    for m in reader.iter_metadata():
                        if m.name == "mavswarm.counts" and m.name in rec.metadata:
                            rec.metadata[m.name] = {**rec.metadata[m.name], **m.metadata}
                        else:
                            rec.metadata.setdefault(m.name, m.metadata)
                    for a in reader.iter_attachments():
                        rec.attachments.setdefault(a.name, a.data)
                except (McapError, OSError, ValueError, EOFError, struct.error) as exc:
                    raise RecordingError(f"{p}: cannot read its metadata: {exc}") from None
        return rec

    def messages(self, start_ns: int | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Every message of every file, in log-time order (from ``start_ns`` on)."""
        with ExitStack() as stack:
            iters = []
            for p in self.paths:
                _, reader = stack.enter_context(_reader(p))
                iters.append(reader.iter_messages(starting_at=start_ns, log_time_order=True))
            merged = heapq.merge(*iters, key=lambda item: item[2].log_time) if len(iters) > 1 else iters[0]
            try:
                yield from merged
            except (McapError, OSError, ValueError, EOFError, struct.error) as exc:
                raise RecordingError(f"{', '.join(map(str, self.paths))}: cannot read a message: {exc}") from None


class _reader:
    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> tuple[Any, Any]:
        try:
            self.f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: {exc.strerror}") from None
        try:
            return self.f, make_reader(self.f)
        except (McapError, OSError, ValueError, EOFError, struct.error) as exc:
            self.f.close()
            raise RecordingError(f"{self.path}: not a readable MCAP file ({exc}); if its writer was killed, "
                                 f"run `mavswarm recover {self.path}`") from None

    def __exit__(self, *exc: object) -> None:
        self.f.close()


def recording_paths(path: Path) -> list[Path]:
    """``path`` itself, or the parts ``<stem>_0.mcap``, ``<stem>_1.mcap``, ... of a split recording."""
    if path.exists():
        return [path]
    parts = []
    while (p := split_names(path, len(parts))).exists():
        parts.append(p)
    if not parts:
        raise RecordingError(f"{path}: no such file (nor split parts {path.stem}_0{path.suffix}, ...)")
    return parts
