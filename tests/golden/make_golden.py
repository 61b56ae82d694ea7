"""Writes tests/golden/<scenario>.json: each built-in scenario's metrics.json as `mavswarm run` gives it
(lockstep, seed 0, the scenario's defaults), without what depends on the machine (VOLATILE). Lockstep is
deterministic, so these hold the code's behaviour: a structural change must leave them equal
(tests/test_golden.py); a field that changes on purpose is changed in its own commit, with the reason.

    .venv/bin/python tests/golden/make_golden.py [SCENARIO ...]     (default: every built-in scenario)
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from mavswarm.deploy.launcher import MEASURED_KEYS  # noqa: E402
from mavswarm.scenario import BUILTIN  # noqa: E402

VOLATILE = ("wall_s", "rtf", "agent_step_us_p50", "agent_step_us_p99", *MEASURED_KEYS)


def flown(name: str) -> dict:
    """The scenario's metrics from a real run, the volatile fields taken out."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        r = subprocess.run([sys.executable, "-m", "mavswarm", "run", "--scenario", name, "--mode", "lockstep",
                            "--seed", "0", "--no-record", "--quiet", "--out", str(out)], cwd=ROOT,
                           capture_output=True, text=True, timeout=3600)
        if r.returncode != 0:
            raise RuntimeError(f"{name}: mavswarm run exited {r.returncode}: {r.stderr[-2000:]}")
        m = json.loads((out / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in VOLATILE}


def main(names: list[str]) -> int:
    for name in names or BUILTIN:
        m = flown(name)
        (HERE / f"{name}.json").write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
        print(f"{name}: {len(m)} fields, min pair {m['min_pair_distance_m']}, collisions {m['collisions']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
