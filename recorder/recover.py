"""``mavswarm recover``: a valid, indexed MCAP from a recording whose writer died (kill -9, power loss).

A killed writer leaves the records it had flushed but no summary, footer or closing magic, and possibly half
a record at the end; ``make_reader`` cannot open such a file. Recovery walks the records by their length
prefixes, keeps every complete one (a chunk whose CRC or compression fails is skipped and counted), and
writes schemas, channels, messages, attachments and metadata into a new file with a fresh index. The
per-key counts the recorder writes at close are recomputed from what was kept.
"""

from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from mavswarm.recorder.mcap_writer import PROFILE, KeyCounts, missing

MAGIC = b"\x89MCAP0\r\n"
_OPCODE_FOOTER = 0x02
_PREFIX = struct.Struct("<BQ")


class RecoverError(Exception):
    """The file cannot be recovered; the message says why."""


@dataclass
class RecoverResult:
    source: Path
    out: Path
    messages: int = 0
    channels: int = 0
    chunks_skipped: int = 0
    trailing_bytes: int = 0  # bytes after the last complete record (a record cut short)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    complete: bool = False  # the source had its footer: nothing was missing
    counts: dict[str, KeyCounts] = field(default_factory=dict)

    def line(self) -> str:
        span = ""
        if self.first_log_ns is not None:
            span = f", {(self.last_log_ns - self.first_log_ns) * 1e-9:.2f} s of log time"
        tail = " (the source was complete)" if self.complete else (
            f"; dropped {self.trailing_bytes} trailing bytes of an incomplete record" if self.trailing_bytes else "")
        skipped = f"; skipped {self.chunks_skipped} damaged chunks" if self.chunks_skipped else ""
        return (f"mavswarm recover: {self.source} -> {self.out}: kept {self.messages} messages on {self.channels} "
                f"channels{span}{tail}{skipped}")


def default_out(src: Path) -> Path:
    if src.name.endswith(".mcap.active"):
        return src.with_name(src.name[: -len(".active")])
    return src.with_name(src.stem + ".recovered.mcap")


def _complete_records(data: mmap.mmap | bytes) -> tuple[int, bool]:
    """(end of the last complete record, whether a footer was reached) walking the length prefixes."""
    pos = end = len(MAGIC)
    n = len(data)
    while pos + _PREFIX.size <= n:
        opcode, length = _PREFIX.unpack_from(data, pos)
        stop = pos + _PREFIX.size + length
        if stop > n:
            break
        end = pos = stop
        if opcode == _OPCODE_FOOTER:
            return end, True
    return end, False


class _Bounded:
    """A file read up to ``limit`` bytes: the reader sees the end where the complete records end."""

    def __init__(self, f, limit: int):
        self.f, self.left = f, limit

    def read(self, n: int = -1) -> bytes:
        n = self.left if n < 0 else min(n, self.left)
        data = self.f.read(n)
        self.left -= len(data)
        return data


def recover(src: Path, out: Path | None = None) -> RecoverResult:
    src = Path(src)
    out = Path(out) if out is not None else default_out(src)
    if out.exists() and out.resolve() == src.resolve():
        raise RecoverError(f"{src}: the output would overwrite the input; pass -o OUT")
    if out.exists():
        raise RecoverError(f"{out} exists; remove it or pass -o OUT")
    try:
        f = open(src, "rb")
    except OSError as exc:
        raise RecoverError(f"{src}: {exc.strerror}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise RecoverError(f"{src}: {size} bytes is too short to be an MCAP file")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            if data[: len(MAGIC)] != MAGIC:
                raise RecoverError(f"{src}: not an MCAP file (bad magic)")
            end, footer = _complete_records(data)
        res = RecoverResult(src, out, trailing_bytes=0 if footer else size - end, complete=footer)
        f.seek(len(MAGIC))
        records = StreamReader(_Bounded(f, end - len(MAGIC)), skip_magic=True, emit_chunks=True).records
        try:
            first = next(records)
        except Exception:  # (nothing complete, or not parseable)
            first = None
        if not isinstance(first, Header):
            raise RecoverError(f"{src}: holds no complete MCAP header record; nothing to recover")
        _copy(first, records, out, res)
    return res


def _copy(header: Header, records, out: Path, res: RecoverResult) -> None:  # noqa: C901 - a branch per MCAP record kind, in one pass over a damaged file
    """Stream every complete record after ``header`` into a new, indexed file ``out``."""
    tmp = out.with_name(out.name + ".recovering")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    has_counts = False
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=header.profile or PROFILE, library=header.library)

        def take(rec) -> None:
            nonlocal has_counts
            if isinstance(rec, Schema):
                if rec.id and rec.id not in schema_ids:
                    schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channel_ids:
                    channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                    topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                cid = channel_ids.get(rec.channel_id)
                if cid is None:
                    return  # its channel record was lost with a damaged chunk
                w.add_message(cid, log_time=rec.log_time, data=rec.data, publish_time=rec.publish_time,
                              sequence=rec.sequence)
                res.messages += 1
                res.first_log_ns = rec.log_time if res.first_log_ns is None else min(res.first_log_ns, rec.log_time)
                res.last_log_ns = rec.log_time if res.last_log_ns is None else max(res.last_log_ns, rec.log_time)
                c = res.counts.setdefault(topics[rec.channel_id], KeyCounts())
                c.received += 1
                if rec.sequence:
                    c.gaps += missing(c.last_seq, rec.sequence)
                    c.last_seq = rec.sequence
            elif isinstance(rec, Attachment):
                w.add_attachment(create_time=rec.create_time, log_time=rec.log_time, name=rec.name,
                                 media_type=rec.media_type, data=rec.data)
            elif isinstance(rec, Metadata):
                has_counts |= rec.name == "mavswarm.counts"
                w.add_metadata(rec.name, dict(rec.metadata))

        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception:  # (a record whose fields do not parse: the rest cannot be trusted)
                break
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception:  # (bad CRC or compression: this chunk's messages are lost)
                    res.chunks_skipped += 1
                    continue
                for r in inner:
                    take(r)
            else:
                take(rec)
        res.channels = len(res.counts)
        if not has_counts:
            w.add_metadata("mavswarm.counts", {k: c.text() for k, c in sorted(res.counts.items())})
        w.add_metadata("mavswarm.recover", {
            "source": str(res.source), "messages": str(res.messages), "trailing_bytes": str(res.trailing_bytes),
            "chunks_skipped": str(res.chunks_skipped), "counts_recomputed": str(not has_counts).lower()})
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out)


def main(src: Path, out: Path | None) -> int:
    res = recover(src, out)
    print(res.line())
    return 0
