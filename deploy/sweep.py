"""``mavswarm sweep``: one scenario over seeds and parameter values, one ``mavswarm run`` per point.

Every point gets a folder under ``OUT/points/`` with the scenario it flies (the base scenario with the
point's ``--set`` values, written as a file) and the run's output; a point whose ``run/metrics.json``
exists is done and is not flown again, so an interrupted sweep resumes where it stopped. ``OUT/sweep.json``
records what the sweep is: a folder holding another sweep is refused. At the end (and after each point)
``sweep.csv`` has one row per point — its parameters, seed, status, every metric, its log — and
``sweep.md`` a table of each metric's median and min..max per parameter value, with plots.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mavswarm.scenario import Scenario, ScenarioError, load, parse_setting, with_settings

SUMMARY = ("collisions", "obstacle_collisions", "min_pair_distance_m", "min_obstacle_clearance_m", "equilibrium_time_s",
           "equilibrium_settled_m", "goal_reached_time_s", "final_components", "polarization", "localization_rmse_m", "rtf")


class SweepError(ValueError):
    """A sweep that cannot start: the message names the flag or folder."""


@dataclass(frozen=True)
class Point:
    name: str  # folder name under OUT/points
    seed: int
    params: tuple[tuple[str, Any], ...]  # (section.field, value)


def parse_seeds(text: str) -> list[int]:
    """``0-9``, ``3``, ``0,2,5`` or ``0-4,10``: the seeds, in order, each once."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            a, dash, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if dash else int(a)
            if lo < 0 or hi < lo:
                raise ValueError
            seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    except ValueError:
        raise SweepError(f"--seeds {text!r}: expected seeds >= 0 such as 0-9, 3 or 0,2,5 (a range low-high, not empty)") from None
    return seeds


def _split_values(raw: str) -> list[str]:
    """``1.25,1.5`` -> two values; commas inside [ ] (a list value) do not split."""
    out, depth, cur = [], 0, ""
    for ch in raw:
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [v.strip() for v in out if v.strip()]


def parse_sets(texts: list[str], base: Scenario) -> list[tuple[str, list[Any]]]:
    """``section.field=v1,v2,...`` flags -> [(key, [values])], each value checked against the scenario."""
    out = []
    for text in texts:
        key, sep, raw = text.partition("=")
        values = _split_values(raw) if sep else []
        if not values:
            raise SweepError(f"--set {text!r}: expected SECTION.FIELD=V1,V2,... e.g. rules.Lr=1.25,1.5,2.0")
        parsed = []
        for v in values:
            try:
                section, name, value = parse_setting(f"{key}={v}")
                with_settings(base, [(section, name, value)], f"--set {key}={v}")
            except ScenarioError as exc:
                raise SweepError(str(exc)) from None
            parsed.append(value)
        if any(k == key.strip() for k, _ in out):
            raise SweepError(f"--set {key.strip()}: given twice; put all its values in one flag")
        out.append((key.strip(), parsed))
    return out


def points(sets: list[tuple[str, list[Any]]], seeds: list[int]) -> list[Point]:
    combos = list(itertools.product(*[vals for _, vals in sets])) if sets else [()]
    out = []
    for k, combo in enumerate(combos):
        params = tuple((key, v) for (key, _), v in zip(sets, combo))
        for s in seeds:
            out.append(Point(f"p{k:03d}-seed{s}", s, params))
    return out


def _jsonable(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def run(scenario: str, seeds: list[int], set_flags: list[str], out: Path, *, agents: int | None = None,
        duration: float | None = None, sensors: str | None = None, jobs: int | None = None, record: bool = False,
        command: list[str] | None = None) -> dict:
    """Fly every point not flown yet; write sweep.csv and sweep.md. Returns the summary counts."""
    base = load(scenario).with_overrides(agents=agents, duration_s=duration, sensors=sensors)
    sets = parse_sets(set_flags, base)
    spec = {"scenario": scenario, "seeds": seeds, "set": [[k, [_jsonable(v) for v in vals]] for k, vals in sets],
            "agents": agents, "duration_s": duration, "sensors": sensors, "record": record}
    out.mkdir(parents=True, exist_ok=True)
    spec_path = out / "sweep.json"
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text())
        except (OSError, ValueError):
            raise SweepError(f"--out {out}: sweep.json there is unreadable; choose another folder") from None
        if old != spec:
            raise SweepError(f"--out {out}: holds another sweep ({old.get('scenario')}, seeds {old.get('seeds')}, "
                             f"set {old.get('set')}); choose another folder or repeat that sweep's flags to resume it")
    elif any(out.iterdir()):
        raise SweepError(f"--out {out}: not empty and not a sweep; choose a new or empty folder")
    spec_path.write_text(json.dumps(spec, indent=1) + "\n")
    pts = points(sets, seeds)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    # one run already uses every core (one process per MAV): side by side only where cores are left over
    jobs = jobs or max(1, cores // max(2, min(base.swarm.agents, 8)))
    cmd = command or [sys.executable, "-m", "mavswarm"]
    todo = [p for p in pts if not (out / "points" / p.name / "run" / "metrics.json").is_file()]
    print(f"sweep: {len(pts)} points, {len(pts) - len(todo)} already done, {len(todo)} to fly, {jobs} at a time", flush=True)
    running: list[tuple[Point, subprocess.Popen, Any]] = []
    done = len(pts) - len(todo)
    t0 = time.monotonic()
    queue = list(todo)
    try:
        while queue or running:
            while queue and len(running) < jobs:
                p = queue.pop(0)
                running.append((p, *_start(base, p, out, cmd, record)))
            time.sleep(0.2)
            for item in list(running):
                p, proc, log = item
                if proc.poll() is None:
                    continue
                log.close()
                running.remove(item)
                done += 1
                status = _status(out, p)
                el = time.monotonic() - t0
                print(f"sweep: [{done}/{len(pts)}] {p.name} {dict(p.params) or ''} {status}; {el:.0f} s", flush=True)
                write_tables(out, pts, sets)
    finally:
        for _p, proc, log in running:  # interrupted: stop what is flying (it is flown again next time)
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
    rows = write_tables(out, pts, sets)
    failed = [r for r in rows if r["status"] != "done"]
    print(f"sweep: {len(rows) - len(failed)} of {len(rows)} points done, {len(failed)} failed; "
          f"wrote {out / 'sweep.csv'}, {out / 'sweep.md'}", flush=True)
    return {"points": len(rows), "failed": len(failed)}


def run_args(base: Scenario, p: Point, folder: Path) -> list[str]:
    """The ``mavswarm run`` arguments that fly point ``p`` (its scenario written into ``folder``): the fields the
    command line carries (agents, duration, sensors) are the point's own where it sets them, the sweep's else
    (which may hold the sweep's own ``--agents`` / ``--duration``: those are not in the base's text)."""
    sc = with_settings(base, [(*k.split(".", 1), v) for k, v in p.params], "--set")
    path = folder / "scenario.toml"
    path.write_text(sc.source)
    own = {k for k, _ in p.params}

    def pick(key: str, mine, theirs):
        return mine if key in own else theirs

    return ["run", "--scenario", str(path.resolve()), "--seed", str(p.seed),
            "--agents", str(pick("swarm.agents", sc.swarm.agents, base.swarm.agents)),
            "--duration", repr(pick("run.duration_s", sc.run.duration_s, base.run.duration_s)),
            "--sensors", pick("sensors.mode", sc.sensors.mode, base.sensors.mode), "--out", str(folder / "run"),
            "--quiet", "--namespace", f"sweep{uuid.uuid4().hex[:8]}"]


def _start(base: Scenario, p: Point, out: Path, cmd: list[str], record: bool):
    folder = out / "points" / p.name
    folder.mkdir(parents=True, exist_ok=True)
    args = cmd + run_args(base, p, folder)
    if not record:
        args.append("--no-record")
    log = (folder / "run.log").open("w")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL), log


def _status(out: Path, p: Point) -> str:
    m = out / "points" / p.name / "run" / "metrics.json"
    if not m.is_file():
        return f"failed (see {out / 'points' / p.name / 'run.log'})"
    try:
        metrics = json.loads(m.read_text())
    except ValueError:
        return "failed (metrics.json unreadable)"
    return f"done: collisions {metrics.get('collisions')}, min pair {metrics.get('min_pair_distance_m')}, rtf {metrics.get('rtf')}"


def write_tables(out: Path, pts: list[Point], sets: list[tuple[str, list[Any]]]) -> list[dict]:
    rows = []
    keys: list[str] = []
    for p in pts:
        folder = out / "points" / p.name
        m_path = folder / "run" / "metrics.json"
        row: dict[str, Any] = {"point": p.name, "seed": p.seed, **{k: json.dumps(_jsonable(v)) if isinstance(v, (list, tuple)) else v
                                                                   for k, v in p.params}}
        if m_path.is_file():
            metrics = json.loads(m_path.read_text())
            row["status"] = "done"
            for k, v in metrics.items():
                if isinstance(v, (int, float, str, bool)) or v is None:
                    row[k] = v
                    if k not in keys:
                        keys.append(k)
        else:
            row["status"] = "failed" if (folder / "run.log").is_file() else "not run"
        row["log"] = str(folder / "run.log")
        rows.append(row)
    fields = ["point", "seed", *[k for k, _ in sets], "status", *[k for k in keys if k != "seed"], "log"]
    with (out / "sweep.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    _markdown(out, rows, sets)
    return rows


def _stats(vals: list) -> str:
    xs = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    if not xs:
        return "—"
    xs.sort()
    med = xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])
    return f"{med:.4g} ({xs[0]:.4g}..{xs[-1]:.4g})"


def _markdown(out: Path, rows: list[dict], sets: list[tuple[str, list[Any]]]) -> None:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k, _ in sets), []).append(r)
    head = [k for k, _ in sets] + ["runs", "collision-free"] + list(SUMMARY)
    lines = ["# mavswarm sweep", "", "Median (min..max) over the seeds of each parameter value.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for combo, rs in groups.items():
        ok = [r for r in rs if r["status"] == "done"]
        free = sum(1 for r in ok if r.get("collisions") == 0 and not r.get("obstacle_collisions"))
        cells = [str(c) for c in combo] + [f"{len(ok)}/{len(rs)}", f"{free}/{len(ok)}"] + [_stats([r.get(k) for r in ok]) for k in SUMMARY]
        lines.append("| " + " | ".join(cells) + " |")
    figs = _plots(out, groups, sets)
    lines += [""] + [f"![{name}]({name})" for name in figs]
    (out / "sweep.md").write_text("\n".join(lines) + "\n")


def _plots(out: Path, groups: dict[tuple, list[dict]], sets: list[tuple[str, list[Any]]]) -> list[str]:
    """Each summary metric against the first numeric swept parameter: median and min..max per value."""
    numeric = [i for i, (_, vals) in enumerate(sets) if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)]
    if not numeric:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i = numeric[0]
    names = []
    for metric in ("min_pair_distance_m", "equilibrium_time_s", "goal_reached_time_s", "localization_rmse_m"):
        xs, med, lo, hi = [], [], [], []
        for combo, rs in sorted(groups.items(), key=lambda kv: kv[0][i]):
            vals = sorted(r[metric] for r in rs if r["status"] == "done" and isinstance(r.get(metric), (int, float)))
            if vals:
                xs.append(combo[i])
                med.append(vals[len(vals) // 2])
                lo.append(vals[0])
                hi.append(vals[-1])
        if not xs:
            continue
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        ax.errorbar(xs, med, yerr=[[m - a for m, a in zip(med, lo)], [b - m for m, b in zip(med, hi)]], fmt="o-", capsize=4)
        ax.set_xlabel(sets[i][0])
        ax.set_ylabel(metric)
        ax.set_title(f"{metric} against {sets[i][0]} (median, min..max over seeds)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        name = f"sweep_{metric}.png"
        fig.savefig(out / name)
        plt.close(fig)
        names.append(name)
    return names
