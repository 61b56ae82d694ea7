"""The paper's claims over many seeds: one `mavswarm sweep` per built-in scenario, then one table.

For each scenario, `mavswarm sweep --scenario NAME --seeds SEEDS --out OUT/NAME` (resumable: points
already flown are not flown again), then from each sweep.csv: how many runs were collision-free (no MAV
pair and no MAV-obstacle contact), the closest pair and the obstacle clearance of the worst seed, the
equilibrium and goal times (median and worst; a run that never got there is counted as such), the final
components (worst) and the localization RMSE (median and worst). Writes OUT/claims.md and prints it. Not
a test: the table goes in docs/results.md.

    .venv/bin/python bench/claims.py [--seeds 0-9] [--scenarios sim1 sim2 ...] [--out runs/claims] [--jobs N]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import ROOT, cpu_model

sys.path.insert(0, str(ROOT))
from mavswarm.scenario import BUILTIN, load


def _num(v: str) -> float | None:
    try:
        return float(v) if v not in ("", "None", "null") else None
    except ValueError:
        return None


def _time(rows: list[dict], key: str) -> str:
    """Median (worst) of a time metric; runs that never got there are said, not dropped."""
    xs = [_num(r[key]) for r in rows]
    got = sorted(x for x in xs if x is not None)
    missing = len(xs) - len(got)
    if not got:
        return "not reached"
    text = f"{statistics.median(got):.2f} ({got[-1]:.2f})"
    return text + (f", not reached in {missing}" if missing else "")


def row(name: str, rows: list[dict], has_target: bool, has_obstacles: bool) -> str:
    done = [r for r in rows if r["status"] == "done"]
    free = sum(1 for r in done if _num(r["collisions"]) == 0 and not _num(r["obstacle_collisions"]))
    pair = min(_num(r["min_pair_distance_m"]) for r in done)
    clear = [_num(r["min_obstacle_clearance_m"]) for r in done]
    clear_s = f"{min(c for c in clear if c is not None):.3f}" if has_obstacles and any(c is not None for c in clear) else "—"
    comps = max(int(_num(r["final_components"])) for r in done)
    rmse = sorted(_num(r["localization_rmse_m"]) for r in done)
    failed = len(rows) - len(done)
    cells = [name, done[0]["agents"], f"{free}/{len(done)}" + (f" ({failed} failed)" if failed else ""), f"{pair:.3f}", clear_s,
             _time(done, "equilibrium_time_s"), _time(done, "goal_reached_time_s") if has_target else "— (no target)",
             str(comps), f"{statistics.median(rmse):.3f} ({rmse[-1]:.3f})"]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--scenarios", nargs="+", default=list(BUILTIN))
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "claims")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="fly every sweep with this scenario field set (e.g. run.pipeline=false)")
    a = ap.parse_args()
    settings = "".join(f", `--set {s}`" for s in a.set)
    lines = [f"Seeds {a.seeds}{settings}, one `mavswarm sweep` per scenario ({cpu_model()}). Worst = the worst seed.", "",
             "| scenario | agents | collision-free runs | min pair [m] (worst) | obstacle clearance [m] (worst) "
             "| equilibrium [s] median (worst) | goal reached [s] median (worst) | final components (worst) "
             "| localization RMSE [m] median (worst) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in a.scenarios:
        out = a.out / name
        cmd = [sys.executable, "-m", "mavswarm", "sweep", "--scenario", name, "--seeds", a.seeds, "--out", str(out)]
        if a.jobs:
            cmd += ["--jobs", str(a.jobs)]
        for setting in a.set:
            cmd += ["--set", setting]
        r = subprocess.run(cmd, cwd=ROOT)
        if r.returncode not in (0, 1):  # 1: some runs failed, which the table says
            raise SystemExit(f"sweep of {name} could not run (exit {r.returncode})")
        with (out / "sweep.csv").open() as f:
            rows = list(csv.DictReader(f))
        sc = load(name)
        lines.append(row(name, rows, sc.target is not None, bool(sc.obstacles)))
    text = "\n".join(lines) + "\n"
    (a.out / "claims.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
