"""Behaviour held still: every built-in scenario's metrics (lockstep, seed 0) equal the golden files written
by tests/golden/make_golden.py before the structure work began (the structure issue: "no behaviour
changes"). sim1 and exp4 fly on every `make test`, the others in the slow suite."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.golden.make_golden import flown

GOLDEN = Path(__file__).resolve().parent / "golden"


def check(name: str) -> None:
    want = json.loads((GOLDEN / f"{name}.json").read_text())
    got = json.loads(json.dumps(flown(name)))  # through JSON, as the file was written
    changed = {k: (want.get(k), got.get(k)) for k in sorted(set(want) | set(got)) if want.get(k) != got.get(k)}
    assert not changed, f"{name}: metrics differ from tests/golden/{name}.json (golden, now): {changed}"


@pytest.mark.parametrize("name", ["sim1", "exp4"])
def test_metrics_equal_the_golden_files(name):
    check(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sim2", "exp3", "exp3-fast", "crossing"])
def test_metrics_equal_the_golden_files_slow(name):
    check(name)
