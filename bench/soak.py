"""`make test` again and again, each time in a fresh clone, the way CI runs it: does the suite pass every
time on a loaded 2-core machine (issue 11: "10 times in a row")?

Clones the committed HEAD of this repository (`git clone`, so what is not committed is not tested) into a
temporary folder per run, runs `make test` there (its own venv, as CI does), and prints one line per run —
passed or failed, the pytest summary, the wall time, the host's steal — then the tally. ``--parallel 2``
runs two suites side by side: each loads the machine for the other, which is the point. The failing
runs' logs are kept (their path is printed); the clones of passing runs are removed. Not a test.

    python bench/soak.py [--runs 10] [--parallel 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_rtf import ROOT, cpu_model, cpu_times, steal_percent

SUMMARY = re.compile(r"^=*\s*(\d+ (passed|failed).*?)\s*=*$")
RUNNING: set[subprocess.Popen] = set()  # the suites running now (stopped, with all they started, on Ctrl-C)
CLONES: set[Path] = set()  # their clones (removed on Ctrl-C too)


def one(k: int, rev: str, keep: Path) -> tuple[int, bool, str, float, float]:
    """Run k in a fresh clone; (k, passed, the pytest summary line, wall seconds, steal %)."""
    work = Path(tempfile.mkdtemp(prefix=f"soak{k}-"))
    CLONES.add(work)
    log = keep / f"run{k}.log"
    before, t0 = cpu_times(), time.monotonic()
    subprocess.run(["git", "clone", "-q", str(ROOT), str(work / "repo")], check=True)
    subprocess.run(["git", "checkout", "-q", rev], cwd=work / "repo", check=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    with open(log, "w") as f:
        # a session of its own: the suite and everything it started go when this script is stopped
        p = subprocess.Popen(["make", "test"], cwd=work / "repo", stdout=f, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
        RUNNING.add(p)
        p.wait()
        RUNNING.discard(p)
    wall, steal = time.monotonic() - t0, steal_percent(before, cpu_times())
    summary = ""
    for line in log.read_text(errors="replace").splitlines():
        m = SUMMARY.match(line.strip())
        if m:
            summary = m.group(1)
    passed = p.returncode == 0
    shutil.rmtree(work, ignore_errors=True)
    CLONES.discard(work)
    if passed:
        log.unlink()
    return k, passed, summary, wall, steal


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--parallel", type=int, default=1, help="suites run side by side (default 1)")
    ap.add_argument("--keep", type=Path, default=None, help="where the failing runs' logs go (default: a temporary folder)")
    args = ap.parse_args()
    # started as a background job, SIGINT is ignored, and the suites would inherit that: restore it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if args.runs < 1 or args.parallel < 1:
        raise SystemExit("--runs and --parallel: at least 1")
    rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    keep = args.keep or Path(tempfile.mkdtemp(prefix="soak-logs-"))
    keep.mkdir(parents=True, exist_ok=True)
    print(f"# make test x{args.runs} ({args.parallel} at a time), fresh clones of {rev[:10]}; {cpu_model()}, "
          f"{os.cpu_count()} CPUs; failing logs in {keep}", flush=True)
    results = []
    pool = ThreadPoolExecutor(args.parallel)
    try:
        for k, passed, summary, wall, steal in pool.map(lambda k: one(k, rev, keep), range(1, args.runs + 1)):
            results.append(passed)
            print(f"run {k}: {'passed' if passed else 'FAILED'} — {summary or 'no pytest summary'} — "
                  f"{wall / 60:.1f} min, steal {steal:.1f} %" + ("" if passed else f" — log {keep}/run{k}.log"), flush=True)
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        for p in list(RUNNING):  # each suite's session: make, pytest and every process a test started
            try:
                os.killpg(p.pid, signal.SIGINT)  # pytest tears its fixtures down (namespaces, processes)
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for work in list(CLONES):
            shutil.rmtree(work, ignore_errors=True)
        print(f"# stopped: {sum(results)} of {len(results)} finished runs passed", flush=True)
        os._exit(130)
    pool.shutdown()
    print(f"# {sum(results)} of {len(results)} passed")
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
