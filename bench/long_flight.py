"""A long flight (the faults issue's item 4): realtime sim1 for 30 minutes with recording on, every process's
memory sampled while it flies. Prints, per kind of process, the resident memory after the first minute and
at the end and its growth; the recorder's dropped messages and gaps; collisions and components. Not a
test: a benchmark that prints figures.

    .venv/bin/python bench/long_flight.py [--minutes 30] [--scenario sim1] [--out DIR]

Memory is RSS from /proc/PID/status (the process's own pages and its share of the libraries it maps, as
`ps` shows it), sampled every 10 s for every process of the run (the launcher's children).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from lockstep_rtf import cpu_model, cpu_times, steal_percent  # noqa: E402 - found through the sys.path entry above

SAMPLE_S = 10.0


def children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc/*/stat's parent ids)."""
    parent: dict[int, int] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                parent[int(p.name)] = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, frontier = [], [pid]
    while frontier:
        nxt = [c for c, pp in parent.items() if pp in frontier]
        out += nxt
        frontier = nxt
    return out


def rss_and_name(pid: int, launcher: int) -> tuple[float, str] | None:
    """(RSS [MB], kind) of a process of the run; None for anything else."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None
    rss = next((int(line.split()[1]) / 1024.0 for line in status.splitlines() if line.startswith("VmRSS:")), None)
    args = [a.decode(errors="replace") for a in cmd if a]
    if rss is None:
        return None
    if any("forkserver" in a for a in args):  # the preloaded server, and the agents forked from it
        return rss, "agent server" if ppid == launcher else "agent"
    if "mavswarm" not in " ".join(args):
        return None
    return rss, next((a for a in args if a in ("world", "agent", "record", "router")), "other")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--scenario", default="sim1")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="long-flight-")) / "run"
    duration = 60.0 * args.minutes
    cpu0 = cpu_times()
    run = subprocess.Popen([sys.executable, "-m", "mavswarm", "run", "--scenario", args.scenario, "--mode", "realtime",
                            "--duration", repr(duration), "--out", str(out), "--quiet"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    series: dict[int, list[tuple[float, float, str]]] = {}  # pid -> [(t, rss MB, kind)]
    while run.poll() is None:
        t = time.monotonic() - t0
        for pid in children(run.pid):
            got = rss_and_name(pid, run.pid)
            if got is not None:
                series.setdefault(pid, []).append((t, got[0], got[1]))
        time.sleep(SAMPLE_S)
    stdout, stderr = run.communicate()
    if run.returncode != 0:
        print(f"the run exited {run.returncode}: {stderr[-2000:]}", file=sys.stderr)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    steal = steal_percent(cpu0, cpu_times())
    print(f"# long flight: {args.scenario}, realtime, {args.minutes:g} min, recording on; {cpu_model()}, "
          f"host steal {'?' if steal is None else f'{steal:.1f}'} %")
    print("| process | count | RSS at 1 min [MB] (median) | RSS at the end [MB] (median) | growth after 1 min (median, worst) |")
    print("|---|---:|---:|---:|---:|")
    by_kind: dict[str, list[tuple[float, float]]] = {}
    for samples in series.values():
        after = [s for s in samples if s[0] >= 60.0]
        if len(after) < 2:
            continue
        by_kind.setdefault(samples[0][2], []).append((after[0][1], after[-1][1]))
    for kind, pairs in sorted(by_kind.items()):
        growth = [(b - a) / a * 100.0 for a, b in pairs]
        print(f"| {kind} | {len(pairs)} | {statistics.median(a for a, _ in pairs):.1f} | "
              f"{statistics.median(b for _, b in pairs):.1f} | {statistics.median(growth):+.1f} %, {max(growth):+.1f} % |")
    rec = [ln for ln in stdout.splitlines() if ln.strip().startswith("recording:")]
    print(f"collisions {m.get('collisions')}, final components {m.get('final_components')}, min pair "
          f"{m.get('min_pair_distance_m')} m, rtf {m.get('rtf')}; {rec[0].strip() if rec else 'no recording line'}")
    return 0 if run.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
