"""``mavswarm record``: every message under ``<ns>/**`` and every liveliness token into MCAP, as it came.

Two threads. The main thread drains Zenoh's own FIFO (Rust side, so the network never waits on Python),
stamps each sample's arrival, counts sequence gaps per key and hands what it drained to a bounded queue; when
the queue is full a sample is dropped and counted, never blocking the swarm behind the recorder. The
writer thread empties the queue into the ``mcap`` writer and flushes a chunk at least every
``FLUSH_S`` seconds, so a killed recorder loses at most that much (``mavswarm recover`` reads the rest).
SIGINT and SIGTERM finalise the file.
"""

from __future__ import annotations

import errno
import json
import shutil
import signal
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from mavswarm import __version__
from mavswarm.console import say
from mavswarm.perception import images
from mavswarm.recorder.mcap_writer import REORDER_WINDOW, RunWriter, cut_of, missing
from mavswarm.wire import codec, keys
from mavswarm.wire.channel import drain, fifo, observing

FLUSH_S = 0.5  # [s] between chunk flushes: at most this much (plus the queue) is lost to a kill -9
IDLE_S = 0.001  # [s] the reader sleeps when Zenoh had nothing
QUIET_S = 0.2  # [s] on SIGINT/SIGTERM, what is still arriving is recorded until this long passes without any
LINGER_S = 3.0  # [s] ... but no longer than this
MIN_FREE_MB = 64.0  # the recording stops while this much is still free on its disk (see DiskGuard)
EXIT_CUT = 3  # the recording was cut short (a full disk): not a crash, so not restarted (nothing would change)
WRITER_ROUND_S = 0.05  # [s] the writer takes what queued up this often: one wake-up per batch, not per message
WAKE_BYTES = 4 << 20  # ... or as soon as this much is waiting


# A skipped number is remembered until the key is this far past it: a sample that late (another route, a
# re-delivery) still takes its gap back; one later still is counted as a duplicate and its gap stays. With
# REORDER_WINDOW (4096) holes per key, a 30-minute realtime sim1 whose router dropped sensor frames on their
# way to the recorder held ~9 MB of them (+12 % RSS); 256 per key is at most ~20 kB.
LATE_WINDOW = 256


@dataclass
class Ledger:
    """Per key, since the writer last looked: samples the queue dropped and sequence numbers never seen."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    last_seq: dict[str, int] = field(default_factory=dict)  # the newest sequence number per key
    holes: dict[str, set[int]] = field(default_factory=dict)  # numbers skipped, within LATE_WINDOW of the newest
    pending: dict[str, list[int]] = field(default_factory=dict)  # key -> [dropped, gaps, duplicates]

    def see(self, key: str, seq: int | None) -> None:
        """A sample's sequence number: newer than the newest (any skipped are gaps), a late one filling a gap
        (it was not lost: the gap is taken back), one that came already (a duplicate), or — far behind the
        newest — a publisher that started again (counted afresh)."""
        if seq is None:
            return
        last = self.last_seq.get(key)
        if last is not None and seq == last + 1:  # the next one, as nearly every sample is: nothing to count
            self.last_seq[key] = seq
            return
        holes = self.holes.get(key)
        if holes is None:
            holes = self.holes[key] = set()
        gaps = dups = 0
        if last is None or seq > last or seq <= last - REORDER_WINDOW:
            if last is not None and seq <= last - REORDER_WINDOW:
                holes.clear()
                last = None
            gaps = missing(last, seq)
            if gaps:
                holes.update(range(max(last + 1, seq - LATE_WINDOW), seq))
            self.last_seq[key] = seq
            if len(holes) > LATE_WINDOW:
                holes.difference_update([h for h in holes if h <= seq - LATE_WINDOW])
        elif seq in holes:
            holes.discard(seq)
            gaps = -1
        else:
            dups = 1
        if gaps or dups:
            with self.lock:
                p = self.pending.setdefault(key, [0, 0, 0])
                p[1] += gaps
                p[2] += dups

    def drop(self, key: str) -> None:
        with self.lock:
            self.pending.setdefault(key, [0, 0, 0])[0] += 1

    def take(self) -> dict[str, list[int]]:
        with self.lock:
            out, self.pending = self.pending, {}
        return out


@dataclass
class Queue:
    """Bounded by bytes: ``offer_all`` refuses what does not fit (and the caller counts a drop) instead of blocking."""

    max_bytes: int
    items: deque = field(default_factory=deque)
    size: int = 0
    closed: bool = False
    cond: threading.Condition = field(default_factory=threading.Condition)

    def offer_all(self, items: list[tuple[tuple, int]]) -> list[tuple]:
        """Each of (item, nbytes) queued while it fits, under one lock for the whole batch Zenoh had (with a lock per
        sample, and the ledger's holes looked up for every one, the reader took 4.0 µs a small sample in one process;
        3.0 now); returns the items refused (the caller counts them)."""
        refused = []
        with self.cond:
            for item, nbytes in items:
                if self.size + nbytes > self.max_bytes:
                    refused.append(item)
                    continue
                self.items.append((item, nbytes))
                self.size += nbytes
            if self.size >= WAKE_BYTES:
                self.cond.notify()
        return refused

    def take_all(self, timeout: float) -> list[tuple]:
        with self.cond:
            if not self.items and not self.closed:
                self.cond.wait(timeout)
            out = [item for item, _ in self.items]
            self.items.clear()
            self.size = 0
            return out

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify()


@dataclass
class DiskGuard:
    """Stops the recording while ``min_free`` bytes are still free where it is written: room for the file's
    index and summary, the recorder's last line and everyone else's logs (PX4's logger stops the same way)."""

    folder: Path
    min_free: int

    def short(self, coming: int) -> str | None:
        """Why writing ``coming`` more bytes must not start, or None."""
        free = shutil.disk_usage(self.folder).free
        if free - coming >= self.min_free:
            return None
        return (f"{self.folder} has {free / 2**20:.1f} MiB free, {coming / 2**20:.1f} MiB were waiting, and "
                f"{self.min_free / 2**20:g} MiB are kept free (--min-free-mb)")


def _writer_loop(w: RunWriter, q: Queue, ledger: Ledger, errors: list[BaseException], guard: DiskGuard | None = None) -> None:
    last_flush = time.monotonic()
    try:
        while True:
            batch = q.take_all(timeout=WRITER_ROUND_S)
            # what the batch adds, plus the chunk the writer holds in memory until it is full
            reason = guard.short(sum(len(item[2]) + 64 for item in batch) + w.chunk_size) if guard and batch else None
            if reason is not None:
                w.cut(reason, time.time_ns())  # the reader sees w.cut_record and stops taking samples
                return
            for kind, key, payload, schema, t, seq, stamp in batch:
                if kind == "data":
                    w.write(key, payload, schema, t, seq, stamp)
                else:
                    w.liveliness(key, kind == "alive", t)
            for key, (dropped, gaps, duplicates) in ledger.take().items():
                w.account(key, dropped, gaps, duplicates)
            if time.monotonic() - last_flush >= FLUSH_S:
                w.flush()
                last_flush = time.monotonic()
            if q.closed and not batch and not q.items:
                break
    except BaseException as exc:  # a full disk: stop writing, report, let the main thread finish
        errors.append(exc)


def main(conf: zenoh.Config, ns: str, out: Path, meta: dict[str, str], attach: list[Path], *,
         split_bytes: int | None = None, split_s: float | None = None, queue_bytes: int = 256 << 20,
         min_free_bytes: int = int(MIN_FREE_MB * (1 << 20)), camera_every: int = 1,
         camera_jpeg: int = 0, compression: str = "zstd") -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    out.parent.mkdir(parents=True, exist_ok=True)
    now = time.time_ns()
    facts = {"mavswarm_version": __version__, "host": socket.gethostname(),
             "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now / 1e9)), **meta, "namespace": ns,
             "camera_every": str(camera_every), "camera_jpeg": str(camera_jpeg if camera_every != 1 else 0),
             "compression": compression}
    guard = DiskGuard(out.parent, min_free_bytes)
    if (reason := guard.short(0)) is not None:
        _say(f"error: not recording: {reason}")
        return EXIT_CUT
    try:
        w = RunWriter(out, metadata={"mavswarm.run": facts},
                      attachments=[(p.name, p.read_bytes(), _media(p), now) for p in attach],
                      split_bytes=split_bytes, split_s=split_s, compression=compression)
    except FileExistsError as exc:
        _say(f"error: {exc} (an earlier recording; a killed one's .active is rebuilt by mavswarm recover)")
        return 2
    q = Queue(queue_bytes)
    ledger = Ledger()
    errors: list[BaseException] = []
    writer = threading.Thread(target=_writer_loop, args=(w, q, ledger, errors, guard), name="mcap-writer", daemon=True)
    writer.start()
    try:
        with zenoh.open(conf) as session, observing(session, ns, "recorder", fifo(1 << 16), fifo(4096)) as (sub, live):
            _say(f"writing {w.active}")
            quiet_since = linger_until = None
            while not errors and w.cut_record is None:
                got = _take(live, sub, q, ledger, camera_every, camera_jpeg if camera_every != 1 else 0)
                now = time.monotonic()
                if stop.is_set():
                    if linger_until is None:
                        linger_until = now + LINGER_S
                    if got:
                        quiet_since = None
                    elif quiet_since is None:
                        quiet_since = now
                    if (quiet_since is not None and now - quiet_since >= QUIET_S) or now >= linger_until:
                        break
                if not got:
                    time.sleep(IDLE_S)
    finally:
        q.close()
        writer.join()
        if not errors:
            w.close()
    return _outcome(w, errors)


def _take(live, sub, q: Queue, ledger: Ledger, camera_every: int = 1, camera_jpeg: int = 0) -> bool:
    """What Zenoh holds for the recorder (tokens, then samples) into the writer's queue; whether there was any.
    A camera image is kept only when its sequence number is a multiple of ``camera_every`` (0: never): the
    images of one frame share their number, so what is kept is whole frames of every MAV's rig. Its number
    is still counted (gaps are the link's, not the decimation's). With ``camera_jpeg`` a raw camera image
    kept is recorded as a JPEG of that quality (a raw image that does not parse is recorded as it came)."""
    batch = []
    for s in drain(live):
        kind = "alive" if s.kind == zenoh.SampleKind.PUT else "gone"
        batch.append(((kind, str(s.key_expr), b"", "", time.time_ns(), None, None), 64))
    samples = drain(sub, 4096)
    got = bool(batch or samples)
    for s in samples:
        key = str(s.key_expr)
        seq, stamp = codec.unpack_attachment(s.attachment)
        ledger.see(key, seq)
        camera = camera_every != 1 and keys.is_camera_image(key)
        if camera and (camera_every == 0 or (seq or 0) % camera_every):
            continue  # not even copied
        payload, schema = s.payload.to_bytes(), codec.schema_of(s.encoding)
        if camera and camera_jpeg and schema == images.RawImage.DESCRIPTOR.full_name:
            jpeg = images.raw_to_jpeg(payload, camera_jpeg)
            if jpeg is not None:
                payload, schema = jpeg, images.CompressedImage.DESCRIPTOR.full_name
        batch.append((("data", key, payload, schema, time.time_ns(), seq, stamp), len(payload) + 128))
    if batch:
        for item in q.offer_all(batch):
            ledger.drop(item[1])
    return got


def _media(path: Path) -> str:
    return "application/toml" if path.suffix == ".toml" else "application/octet-stream"


def _outcome(w: RunWriter, errors: list[BaseException]) -> int:
    """The recorder's last words (its summary on stdout, a line on stderr) and exit status."""
    if errors:
        exc = errors[0]
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:  # filled faster than the guard could see
            _say(f"error: recording cut: the disk is full ({exc}); {w.active} holds what was flushed: "
                 f"mavswarm recover {w.active}")
            return EXIT_CUT
        _say(f"error: writing {w.active} failed: {exc}")
        return 1
    lossy = {k: {"dropped": c.dropped, "gaps": c.gaps} for k, c in sorted(w.totals.items()) if c.dropped or c.gaps}
    summary = {"files": [str(p) for p in w.files], "keys": len(w.totals),
               "messages": sum(c.received for c in w.totals.values()),
               "dropped": sum(c.dropped for c in w.totals.values()),
               "gaps": sum(c.gaps for c in w.totals.values()),
               "duplicates": sum(c.duplicates for c in w.totals.values()), "lossy_keys": lossy,
               "received": {k: c.received for k, c in sorted(w.totals.items())}}
    cut = summary["cut"] = cut_of(w.cut_record)
    if cut is not None:
        at = "?" if cut["at_s"] is None else f"{cut['at_s']:.1f}"
        _say(f"recording cut at t = {at} s: {cut['reason']}; "
             f"{', '.join(str(f) for f in w.files)} complete up to there")
    say(json.dumps(summary), "stdout")  # on a full disk the line on stderr said it
    return EXIT_CUT if cut is not None else 0


def _say(text: str) -> None:
    say(f"mavswarm record: {text}")
