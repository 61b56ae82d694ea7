"""Where a run's time goes: every process's CPU seconds per simulated second and wake-ups per second.

Lockstep cannot run faster than the machine computes: rtf <= cores / (the CPU all processes need per simulated
second). ``CpuSampler`` reads each process's CPU time (``/proc/PID/stat``: utime + stime, all threads) and its
voluntary context switches (``/proc/PID/task/*/status``, summed over threads: each is a thread that blocked and
was woken again) while the run flies, and turns the first and the last sample of each process into rates: CPU
over the simulated time between them, wake-ups over the wall time. The samples are few (every 2 s, longer for big
swarms: well under 1 % of a core); a process that exited keeps its last sample.
"""

from __future__ import annotations

import math
import os
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def read_proc(pid: int, root: Path = Path("/proc")) -> tuple[float, int] | None:
    """(CPU seconds, voluntary context switches) of process ``pid`` so far; None where it cannot be read."""
    try:
        stat = (root / str(pid) / "stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()  # after the command name, which may hold spaces
        cpu = (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime: fields 14 and 15 of proc(5)
        switches = 0
        for task in (root / str(pid) / "task").iterdir():
            try:
                for line in (task / "status").read_text().splitlines():
                    if line.startswith("voluntary_ctxt_switches:"):
                        switches += int(line.split()[1])
                        break
            except OSError:  # the thread ended meanwhile
                continue
        return cpu, switches
    except (OSError, ValueError, IndexError):
        return None


@dataclass(frozen=True)
class Sample:
    cpu_s: float
    wakeups: int
    wall_s: float
    sim_s: float


@dataclass
class CpuSampler:
    reader: Callable[[int], tuple[float, int] | None] = read_proc
    period_s: float = 2.0
    first: dict[str, Sample] = field(default_factory=dict)
    last: dict[str, Sample] = field(default_factory=dict)
    last_at: float = -math.inf

    def maybe_sample(self, wall_s: float, sim_s: float | None, pids: dict[str, int]) -> None:
        """Sample every process of ``pids`` (name -> pid) if the period is up; ``sim_s`` the run's sim time now."""
        if sim_s is None or wall_s - self.last_at < max(self.period_s, 0.02 * len(pids)):
            return
        self.last_at = wall_s
        for name, pid in pids.items():
            got = self.reader(pid)
            if got is None:
                continue
            s = Sample(got[0], got[1], wall_s, sim_s)
            self.first.setdefault(name, s)
            self.last[name] = s

    def rates(self) -> dict[str, tuple[float, float]]:
        """name -> (CPU seconds per simulated second, wake-ups per wall second), for every process sampled twice."""
        out = {}
        for name, a in self.first.items():
            b = self.last[name]
            if b.sim_s > a.sim_s and b.wall_s > a.wall_s:
                out[name] = ((b.cpu_s - a.cpu_s) / (b.sim_s - a.sim_s), (b.wakeups - a.wakeups) / (b.wall_s - a.wall_s))
        return out

    def metrics(self, cores: int | None = None) -> dict:
        """The run's figures: per kind of process (world, router, recorder, the agents' sum, median and max, the
        vehicle bridges' sum), the total, and the rtf the machine's ``cores`` bound lockstep to."""
        r = self.rates()
        if not r:
            return {}
        agents = [v for k, v in r.items() if k.startswith("agent") and k[5:].isdigit()]
        bridges = [v for k, v in r.items() if k.startswith("vehicle")]
        cpu: dict[str, float] = {k: v[0] for k, v in r.items() if not (k.startswith(("agent", "vehicle")) and k[-1].isdigit())}
        wake: dict[str, float] = {k: v[1] for k, v in r.items() if k in cpu}
        for label, group in (("agents", agents), ("vehicles", bridges)):
            if group:
                cpu[f"{label}_sum"] = sum(c for c, _ in group)
                cpu[f"{label}_median"] = statistics.median(c for c, _ in group)
                cpu[f"{label}_max"] = max(c for c, _ in group)
                wake[f"{label}_median"] = statistics.median(w for _, w in group)
                wake[f"{label}_max"] = max(w for _, w in group)
        total = sum(c for c, _ in r.values())
        if cores is None:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return {"cpu_s_per_sim_s": {k: round(v, 4) for k, v in cpu.items()} | {"total": round(total, 4)},
                "wakeups_per_s": {k: round(v, 1) for k, v in wake.items()},
                "cpu_cores": cores, "rtf_cpu_bound": round(cores / total, 3) if total > 0 else None}


def summary_line(m: dict) -> str | None:
    """One line for the run's summary: what each kind of process cost per simulated second, and the bound."""
    c = m.get("cpu_s_per_sim_s")
    if not c:
        return None
    parts = [f"{k} {c[k]:.3f}" for k in ("world", "router", "recorder") if k in c]
    if "agents_sum" in c:
        parts.append(f"agents {c['agents_sum']:.3f} (median {c['agents_median']:.4f}, max {c['agents_max']:.4f})")
    if "vehicles_sum" in c:
        parts.append(f"bridges {c['vehicles_sum']:.3f}")
    return (f"  CPU per simulated second: {', '.join(parts)}; total {c['total']:.3f} s: "
            f"rtf <= {m['cpu_cores']} cores / {c['total']:.3f} = {m['rtf_cpu_bound']}")
