"""Compiled functions never run stale code: numba checks a cached function against its own file only, so a
caller whose file did not change would keep the compiled copy of a callee in another file after the callee
changed. ``mavswarm.jit`` caches under a digest of every compiling file; shown here on a caller and a callee in
two files, edited between two runs, with numba's own cache beside it (which runs the old callee)."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

from mavswarm import jit
from tests.conftest import ROOT
from tests.test_layers import PACKAGES


def test_every_compiling_file_of_ours_goes_through_jit_and_is_in_the_digest():
    compiling, direct = set(), []
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            text = f.read_text()
            if re.search(r"^\s*(from numba import .*njit|import numba)", text, re.M) and f.name != "jit.py":
                direct.append(str(f.relative_to(ROOT)))
            if "from mavswarm.jit import njit" in text:
                compiling.add(f.resolve())
    assert direct == []  # numba.njit straight: its cache would not follow the other files
    assert compiling and compiling <= {f.resolve() for f in jit.sources()}


def test_digest_follows_every_file_and_prune_keeps_the_last_used(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 1\n")
    d0 = jit.digest([a, b])
    b.write_text("y = 2\n")
    assert jit.digest([a, b]) != d0
    assert jit.digest([a, b]) == jit.digest([a, b])
    for k in range(jit.KEEP + 2):
        (tmp_path / "cache" / f"{jit.PREFIX}{k}").mkdir(parents=True)
        (tmp_path / "cache" / f"{jit.PREFIX}{k}").touch()
    (tmp_path / "cache" / "someone-else").mkdir()
    gone = jit.prune(tmp_path / "cache")
    left = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(gone) == 2 and len(left) == jit.KEEP + 1 and "someone-else" in left
    assert jit.cache_base({"NUMBA_CACHE_DIR": "/x"}).as_posix() == "/x"
    assert jit.cache_base({"XDG_CACHE_HOME": "/c"}).as_posix() == "/c/mavswarm/numba"


RUN = """
import sys
sys.path.insert(0, {mods!r})
from pathlib import Path
if {ours}:
    from mavswarm import jit
    jit.cache_dir(jit.sources([Path({mods!r})]))
import caller
print(caller.g())
"""


def _run(tmp_path, ours: bool) -> str:
    mods = tmp_path / ("ours" if ours else "numba")
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", RUN.format(mods=str(mods), ours=ours)], capture_output=True, text=True,
                         env=env, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_an_edited_callee_in_another_file_is_compiled_afresh(tmp_path):
    for ours in (True, False):
        mods = tmp_path / ("ours" if ours else "numba")
        mods.mkdir()
        imp = "from mavswarm.jit import njit" if ours else "from numba import njit"
        (mods / "callee.py").write_text(f"{imp}\n\n@njit(cache=True)\ndef f():\n    return 1\n")
        (mods / "caller.py").write_text(textwrap.dedent(f"""\
            {imp}
            from callee import f

            @njit(cache=True)
            def g():
                return f() + 10
            """))
        assert _run(tmp_path, ours) == "11"
        (mods / "callee.py").write_text(f"{imp}\n\n@njit(cache=True)\ndef f():\n    return 222\n")
    assert _run(tmp_path, True) == "232"  # ours: the caller compiled again with the new callee
    assert _run(tmp_path, False) == "11"  # numba's cache alone: the caller runs the old callee


def test_a_callee_is_compiled_once_whatever_constants_its_compiled_callers_pass():
    """Numba alone types a constant argument of a call from compiled code by its value and compiles the callee once
    for each value (``Literal[int](3)``, ``Literal[int](7)``, ...); through ``mavswarm.jit.njit`` it is compiled once,
    for the arguments' kinds, and every call still computes with its own constants."""
    import numba
    import numpy as np

    def callee(a, k, flag):
        a[k] += 1.0 if flag else 2.0
        return k

    ours, theirs = jit.njit(callee), numba.njit(callee)
    a, b = np.zeros(4), np.zeros(4)
    assert jit.njit(lambda a: ours(a, 3, True) + ours(a, 1, False) + ours(a, 3, False))(a) == 7
    assert numba.njit(lambda a: theirs(a, 3, True) + theirs(a, 1, False) + theirs(a, 3, False))(b) == 7
    assert a.tolist() == b.tolist() == [0.0, 2.0, 0.0, 3.0]
    kinds = [str(t) for t in ours.signatures[0]]
    assert len(ours.signatures) == 1 and kinds[1:] == ["int64", "bool"], ours.signatures
    assert len(theirs.signatures) == 3 and all("Literal" in str(s) for s in theirs.signatures)  # what it spares


def test_no_cached_function_of_ours_is_compiled_for_a_constants_value():
    """Every version of our kernels in the cache (the session's warm-up filled it) is compiled for its arguments'
    kinds: 66 versions, where 115 were, 44 of them for a constant's value (``examine``'s twice over) and 11 for
    writable images beside read-only ones (the detector hands every image over read-only)."""
    import pickle

    from mavswarm.deploy.launcher import warm_up_kernels

    warm_up_kernels()
    found = {}
    for f in jit.cache_dir().rglob("*.nbi"):
        with open(f, "rb") as fh:
            pickle.load(fh)  # numba's version
            _, overloads = pickle.loads(fh.read())
        found[f.name] = [str(key[0]) for key in overloads]
    assert len(found) > 40, sorted(found)
    assert {n: sigs for n, sigs in found.items() if any("Literal" in s for s in sigs)} == {}


BESIDE = """
import sys
sys.path.insert(0, {mods!r})
from pathlib import Path
from mavswarm import jit
jit.cache_dir(jit.sources([Path({mods!r})]))
SETUP = "import sys; sys.path.insert(0, {mods!r}); from pathlib import Path; from mavswarm import jit; " \\
        "jit.cache_dir(jit.sources([Path({mods!r})])); "
with jit.beside("child.f", SETUP + {child!r}) as split:
    import body
    body.g()
print(split, jit.cached("child.f"), jit.cached("body.g"))
"""


def test_a_cold_compile_is_split_over_two_processes_and_a_warm_one_is_not(tmp_path):
    """``jit.beside``: with the child's part not in the cache, a child process compiles it (into the same cache) while
    the body compiles its own; once it is cached, no child runs; a child that fails is said and changes nothing."""
    import os

    if len(os.sched_getaffinity(0)) < 2:
        import pytest

        pytest.skip("one core: nothing is compiled beside")
    mods = tmp_path / "mods"
    mods.mkdir()
    for name, fn in (("child", "f"), ("body", "g")):
        (mods / f"{name}.py").write_text(f"from mavswarm.jit import njit\n\n@njit(cache=True)\ndef {fn}():\n    return 1\n")
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}

    def run(child: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", BESIDE.format(mods=str(mods), child=child)], capture_output=True,
                              text=True, env=env, timeout=300, cwd=ROOT)

    failed = run("raise SystemExit(3)")
    assert failed.returncode == 0 and failed.stdout.split() == ["True", "False", "True"], failed.stderr
    assert "failed (exit 3)" in failed.stderr
    cold = run("import child; child.f()")
    assert cold.returncode == 0 and cold.stdout.split() == ["True", "True", "True"], cold.stderr
    warm = run("raise SystemExit(3)")  # (not run: the child's part is cached)
    assert warm.returncode == 0 and warm.stdout.split() == ["False", "True", "True"] and "failed" not in warm.stderr
