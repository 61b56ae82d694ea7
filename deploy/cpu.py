"""Where a run's time goes: every process's CPU seconds per simulated second and wake-ups per second.

Lockstep cannot run faster than the machine computes: rtf <= cores / (the CPU all processes need per simulated
second). ``CpuSampler`` reads each process's CPU time (``/proc/PID/stat``: utime + stime, all threads) and its
voluntary context switches (``/proc/PID/task/*/status``, summed over threads: each is a thread that blocked and
was woken again) while the run flies, and turns the first and the last sample of each process into rates: CPU
over the simulated time between them, wake-ups over the wall time. A process that exited keeps its last sample.
The reads are not free (a thread's status ~20 us of the launcher's CPU, ~0.6 ms an agent of nine threads): each
kind of read waits after a pass until what the pass cost is at most ``SAMPLING_BUDGET`` of one core.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
SAMPLING_BUDGET = 0.001  # the share of one core that each kind of the launcher's sampling may take
CPU_KEYS = ("cpu_s_per_sim_s", "wakeups_per_s", "cpu_cores", "rtf_cpu_bound")  # what metrics() adds: the host's, not the flight's


def read_cpu(pid: int, root: Path = Path("/proc")) -> float | None:
    """CPU seconds (user + system, every thread) of process ``pid`` so far; None where it cannot be read."""
    try:
        stat = (root / str(pid) / "stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()  # after the command name, which may hold spaces
        return (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime: fields 14 and 15 of proc(5)
    except (OSError, ValueError, IndexError):
        return None


def read_wakeups(pid: int, root: Path = Path("/proc")) -> int | None:
    """Voluntary context switches of every thread of process ``pid`` so far; None where it cannot be read."""
    try:
        switches = 0
        for task in (root / str(pid) / "task").iterdir():
            try:
                for line in (task / "status").read_text().splitlines():
                    if line.startswith("voluntary_ctxt_switches:"):
                        switches += int(line.split()[1])
                        break
            except OSError:  # the thread ended meanwhile
                continue
        return switches
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class Sample:
    value: float
    wall_s: float
    sim_s: float


@dataclass
class CpuSampler:
    """CPU time sampled often (one small read a process: the last sample of a process that exits is at most a
    period old), wake-ups less often (a read per thread). Each kind's period is at least its ``*_period_s`` and
    at least what its last pass cost (``cost_clock``, this thread's CPU time) over ``budget``: 31 processes of
    sim1 read every 1.6 s (CPU) and every 18 s (wake-ups), 104 of 100 agents every 5 s and 60 s. With the
    flight's ``duration_s`` (sim), both are also read the first time the flight is past each of ``MARKS`` of it,
    so that a short flight's rates come from inside it even where its processes are gone at its end."""

    MARKS = (0.5, 0.9)

    cpu_reader: Callable[[int], float | None] = read_cpu
    wake_reader: Callable[[int], int | None] = read_wakeups
    cpu_period_s: float = 0.25  # [s] at least
    wake_period_s: float = 0.5  # [s] at least
    budget: float = SAMPLING_BUDGET
    cost_clock: Callable[[], float] = time.thread_time
    duration_s: float | None = None  # [s] of sim: the flight's, for MARKS
    marks_passed: int = 0
    cpu: tuple[dict[str, Sample], dict[str, Sample]] = field(default_factory=lambda: ({}, {}))
    wake: tuple[dict[str, Sample], dict[str, Sample]] = field(default_factory=lambda: ({}, {}))
    cpu_due: float = -math.inf  # [s] wall time of the next pass
    wake_due: float = -math.inf

    def maybe_sample(self, wall_s: float, sim_s: float | None, pids: dict[str, int], force: bool = False) -> None:
        """Sample the processes of ``pids`` (name -> pid) whose period is up (all: ``force``, the run's end);
        ``sim_s`` the run's sim time now."""
        if sim_s is None:
            return
        while self.duration_s is not None and self.marks_passed < len(self.MARKS) \
                and sim_s >= self.MARKS[self.marks_passed] * self.duration_s:
            self.marks_passed += 1  # a mark passed (one pass for several passed at once)
            force = True
        for kind, reader, period in (("cpu", self.cpu_reader, self.cpu_period_s), ("wake", self.wake_reader, self.wake_period_s)):
            if not force and wall_s < getattr(self, f"{kind}_due"):
                continue
            c0 = self.cost_clock()
            first, last = getattr(self, kind)
            for name, pid in pids.items():
                v = reader(pid)
                if v is not None:
                    first.setdefault(name, Sample(v, wall_s, sim_s))
                    last[name] = Sample(v, wall_s, sim_s)
            setattr(self, f"{kind}_due", wall_s + max(period, (self.cost_clock() - c0) / self.budget))

    def rates(self) -> dict[str, tuple[float, float | None]]:
        """name -> (CPU seconds per simulated second, wake-ups per wall second or None), for every process whose
        CPU was sampled at two sim times."""
        out = {}
        for name, a in self.cpu[0].items():
            b = self.cpu[1][name]
            if b.sim_s <= a.sim_s:
                continue
            w = None
            wa, wb = self.wake[0].get(name), self.wake[1].get(name)
            if wa is not None and wb.wall_s > wa.wall_s:
                w = (wb.value - wa.value) / (wb.wall_s - wa.wall_s)
            out[name] = ((b.value - a.value) / (b.sim_s - a.sim_s), w)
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
        wake: dict[str, float] = {k: v[1] for k, v in r.items() if k in cpu and v[1] is not None}
        for label, group in (("agents", agents), ("vehicles", bridges)):
            if group:
                cpu[f"{label}_sum"] = sum(c for c, _ in group)
                cpu[f"{label}_median"] = statistics.median(c for c, _ in group)
                cpu[f"{label}_max"] = max(c for c, _ in group)
                ws = [w for _, w in group if w is not None]
                if ws:
                    wake[f"{label}_median"] = statistics.median(ws)
                    wake[f"{label}_max"] = max(ws)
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
    parts = [f"{k} {c[k]:.3f}" for k in ("world", "router", "recorder", "launcher") if k in c]
    if "agents_sum" in c:
        parts.append(f"agents {c['agents_sum']:.3f} (median {c['agents_median']:.4f}, max {c['agents_max']:.4f})")
    if "vehicles_sum" in c:
        parts.append(f"bridges {c['vehicles_sum']:.3f}")
    return (f"  CPU per simulated second: {', '.join(parts)}; total {c['total']:.3f} s: "
            f"rtf <= {m['cpu_cores']} cores / {c['total']:.3f} = {m['rtf_cpu_bound']}")
