"""Benchmark: what `mavswarm record` sustains with zero loss.

1. 200-byte messages from 4 publisher processes (BLOCK congestion control, as mavswarm publishes what must
   arrive) at rising total rates; a rate counts as sustained when the publishers reached it (>= 98 %),
   the recorder wrote every message (0 dropped by its queue, 0 sequence gaps) and its writer was at most
   ``MAX_DRAIN_S`` behind when the publishers stopped (so the queue did not merely absorb the burst).
2. 300 kB image-sized messages from one publisher at rising rates: the highest MB/s sustained likewise.

Each step runs ``--seconds`` and is repeated ``--repeat`` times (the median achieved rate is printed).
Not a test: figures go in docs/results.md.

    .venv/bin/python bench/recorder_throughput.py [--seconds 3] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


MAX_DRAIN_S = 1.0  # the writer may end at most this far behind (0.2 s of it is the recorder's quiet wait)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publisher(endpoint: str, key: str, rate: float, seconds: float, size: int) -> None:
    """Child mode: after 'go' on stdin, put ``rate`` messages/s of ``size`` bytes for ``seconds``."""
    import zenoh

    from mavswarm.wire import codec, pb, zconf

    payload = random.Random(key).randbytes(size)
    with zenoh.open(zconf.make_config("client", [endpoint])) as s:
        pub = s.declare_publisher(key, encoding=codec.encoding_for(pb.AgentStatus),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        print("ready", flush=True)
        sys.stdin.readline()
        n = 0
        t0 = time.perf_counter()
        total = int(rate * seconds)
        while n < total:
            due = min(total, int((time.perf_counter() - t0) * rate) + 1)
            while n < due:
                n += 1
                pub.put(payload, attachment=codec.pack_seq(n, n))
            ahead = n / rate - (time.perf_counter() - t0)
            if ahead > 0:
                time.sleep(min(ahead, 0.001))
        took = time.perf_counter() - t0
        pub.undeclare()
    print(json.dumps({"sent": n, "seconds": took}), flush=True)


def step(rate_total: float, publishers: int, size: int, seconds: float) -> dict:
    """One measurement: router, recorder, ``publishers`` processes at ``rate_total`` messages/s in all."""
    py = [sys.executable]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            router = subprocess.Popen(py + ["-m", "mavswarm", "router", "--listen", endpoint], cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
            procs.append(router)
            assert b"ready" in router.stdout.readline()
            out = Path(tmp) / "bench.mcap"
            rec = subprocess.Popen(py + ["-m", "mavswarm", "record", "--out", str(out), "--connect", endpoint,
                                         "--namespace", "bench"], cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, start_new_session=True)
            procs.append(rec)
            assert b"writing" in rec.stderr.readline()
            pubs = []
            for i in range(publishers):
                p = subprocess.Popen(py + [__file__, "--publisher", endpoint, f"bench/p{i}", str(rate_total / publishers),
                                           str(seconds), str(size)], cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
                procs.append(p)
                pubs.append(p)
            for p in pubs:
                assert p.stdout.readline().strip() == "ready"
            for p in pubs:
                p.stdin.write("go\n")
                p.stdin.flush()
            results = [json.loads(p.stdout.readline()) for p in pubs]
            for p in pubs:
                p.wait(timeout=30)
            t_done = time.perf_counter()
            rec.send_signal(signal.SIGTERM)
            summary = json.loads(rec.communicate(timeout=300)[0].decode().strip().splitlines()[-1])
            # the recorder records until 0.2 s pass without traffic, then writes its backlog and closes
            drain_s = time.perf_counter() - t_done
            size_on_disk = out.stat().st_size
        finally:
            for p in procs:
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    sent = sum(r["sent"] for r in results)
    seconds_taken = max(r["seconds"] for r in results)
    received = sum(n for k, n in summary["received"].items() if k.startswith("bench/p"))
    lossy = {k: v for k, v in summary["lossy_keys"].items() if k.startswith("bench/p")}
    achieved = sent / seconds_taken
    return {"target": rate_total, "achieved": achieved, "sent": sent, "received": received,
            "dropped": sum(v["dropped"] for v in lossy.values()), "gaps": sum(v["gaps"] for v in lossy.values()),
            "ok": not lossy and received == sent and achieved >= 0.98 * rate_total and drain_s <= MAX_DRAIN_S,
            "mb_per_s": achieved * size / 1e6, "file_mb": size_on_disk / 1e6, "drain_s": drain_s}


def ladder(rates: list[float], publishers: int, size: int, seconds: float, repeat: int, label: str) -> None:
    print(f"\n## {label}: {publishers} publisher(s), {size} B messages, {seconds:g} s per step, {repeat} runs")
    print("| target msg/s | achieved msg/s (median) | MB/s | dropped | gaps | writer behind at the end [s] | sustained |")
    print("|---:|---:|---:|---:|---:|---:|:---:|")
    best = None
    for rate in rates:
        runs = [step(rate, publishers, size, seconds) for _ in range(repeat)]
        ach = statistics.median(r["achieved"] for r in runs)
        ok = all(r["ok"] for r in runs)
        print(f"| {rate:.0f} | {ach:.0f} | {statistics.median(r['mb_per_s'] for r in runs):.1f} | "
              f"{max(r['dropped'] for r in runs)} | {max(r['gaps'] for r in runs)} | "
              f"{statistics.median(r['drain_s'] for r in runs):.2f} | {'yes' if ok else 'no'} |", flush=True)
        if ok:
            best = (rate, ach * size / 1e6)
        else:
            break
    if best:
        print(f"\nhighest sustained with zero loss: {best[0]:.0f} msg/s ({best[1]:.1f} MB/s)")
    else:
        print("\nnot even the lowest rate was sustained")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--publisher":
        endpoint, key, rate, seconds, size = sys.argv[2:7]
        publisher(endpoint, key, float(rate), float(seconds), int(size))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--small-rates", type=float, nargs="+", default=[5000, 10000, 20000, 40000, 60000, 80000, 120000])
    ap.add_argument("--large-rates", type=float, nargs="+", default=[100, 200, 400, 800, 1200])
    a = ap.parse_args()
    print(f"# mavswarm record throughput, {os.cpu_count()} cores, {platform.python_version()}")
    ladder(a.small_rates, 4, 200, a.seconds, a.repeat, "small messages")
    ladder(a.large_rates, 1, 300_000, a.seconds, a.repeat, "image-sized messages")


if __name__ == "__main__":
    main()
