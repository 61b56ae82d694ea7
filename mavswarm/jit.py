"""mavswarm's compiled functions (numba), cached on disk where no other version of the code shares the cache.

Numba checks a cached function against its own file only: a function whose file did not change keeps the
compiled copy of what it calls in other files, even after those change (numba's documentation, "Notes on
caching": "changes in other files are not detected"). Ours call across files: the detector's tests call the
measurement, the agent's and the world's kernels call the rules and the vehicle model. An edited or upgraded
callee would go on running as before in every cached caller, silently (measured: ``checks.examine`` kept the
old ``measure.measure_region`` until its cache files were deleted). So every function compiled through
``njit`` here is cached in a directory named by a digest of the source of every file of ours that compiles, and of
this one (how they compile): any change to any of them starts afresh.

The directories go into ``NUMBA_CACHE_DIR`` when it is set (the systemd units and the compose file set it),
otherwise into the user's cache directory (``$XDG_CACHE_HOME`` or ``~/.cache``); the ``KEEP`` used last stay,
so that two builds run side by side (an A/B benchmark) do not compile on every start.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numba
from numba.core import types
from numba.core.dispatcher import Dispatcher

KEEP = 4  # digests' caches kept in the cache directory: the ones used last
PREFIX = "mavswarm-"
# the folders that may hold compiled functions (each installed as mavswarm.<folder>), and mavswarm/ itself
FOLDERS = ("wire", "perception", "agent", "world", "vehicle", "recorder", "deploy")

_dir: Path | None = None


def roots() -> list[Path]:
    """The folders of our code: mavswarm/ and each of ``FOLDERS`` where it is installed, none inside another (an
    installed package holds its folders; a checkout keeps them beside mavswarm/)."""
    top = Path(__file__).resolve().parent
    out = [top]
    for name in FOLDERS:
        spec = importlib.util.find_spec(f"mavswarm.{name}")
        if spec is not None and spec.submodule_search_locations:
            out += [p for p in map(Path, spec.submodule_search_locations) if not p.resolve().is_relative_to(top)]
    return out


def sources(folders: list[Path] | None = None) -> list[Path]:
    """Every source file under ``folders`` (default: ours, ``roots()``) that compiles with numba, in a fixed order."""
    out = set()
    for root in roots() if folders is None else folders:
        for f in root.rglob("*.py"):
            if "njit" in f.read_text(encoding="utf-8", errors="replace"):  # this file too: it says how they compile
                out.add(f.resolve())
    return sorted(out, key=lambda f: (f.parent.name, f.name))


def digest(files: list[Path]) -> str:
    """A digest of the files' names (folder and file) and contents, and of numba's version."""
    h = hashlib.sha256(numba.__version__.encode())
    for f in files:
        h.update(f"{f.parent.name}/{f.name}\0".encode())
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def cache_base(environ=os.environ) -> Path:
    """Where the digests' caches go: ``NUMBA_CACHE_DIR``, else the user's cache directory's ``mavswarm/numba``."""
    if environ.get("NUMBA_CACHE_DIR"):
        return Path(environ["NUMBA_CACHE_DIR"])
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mavswarm" / "numba"


def prune(base: Path, keep: int = KEEP) -> list[Path]:
    """Remove the digests' caches in ``base`` but the ``keep`` used last; returns those removed."""
    try:
        dirs = sorted((d for d in base.iterdir() if d.is_dir() and d.name.startswith(PREFIX)),
                      key=lambda d: d.stat().st_mtime, reverse=True)
    except OSError:
        return []
    for d in dirs[keep:]:
        shutil.rmtree(d, ignore_errors=True)  # another process may be removing it too
    return dirs[keep:]


def cache_dir(files: list[Path] | None = None) -> Path:
    """This code's cache directory, chosen (and numba pointed at it) on the first call: the digest of ``files``
    (default: ``sources()``)."""
    global _dir
    if _dir is None:
        base = cache_base()
        d = base / f"{PREFIX}{digest(sources() if files is None else files)}"
        try:
            d.mkdir(parents=True, exist_ok=True)
            os.utime(d)  # used now: kept by prune
            prune(base)
        except OSError:  # nowhere to write it: numba finds no room there and takes its own places (or none)
            pass
        numba.config.CACHE_DIR = str(d)  # read when a function with cache=True is declared
        _dir = d
    return _dir


def cached(name: str) -> bool:
    """Whether this code's cache holds compiled code of ``name``, a function as "module.function" (e.g.
    "checks.camera_frame")."""
    return any(cache_dir().rglob(f"{name}-*.nbi"))


@contextlib.contextmanager
def beside(marker: str, code: str):
    """Compile in two processes at once: ``code`` (Python that compiles some of our functions) in a child process
    while the body compiles the rest, when this code's cache holds no ``marker`` (a function, "module.function", of
    the child's part) and this process may run on more than one core. Compiling holds a core, one function after
    another, and both processes write the one cache (numba replaces its files whole), so whoever loads after finds
    both parts. Yields whether the child runs; a child that failed leaves its part to whoever loads after (it
    compiles it then), and is said in the log."""
    child = None  # (no child where nothing can be cached: it would compile for nobody)
    if len(os.sched_getaffinity(0)) > 1 and os.access(cache_dir(), os.W_OK) and not cached(marker):
        child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE)
    try:
        yield child is not None
    except BaseException:
        if child is not None:
            child.kill()
            child.communicate()
        raise
    if child is not None:
        err = child.communicate()[1]
        if child.returncode:
            logging.getLogger("mavswarm.jit").warning("compiling %r in a child process failed (exit %d), compiled here "
                                                      "instead: %s", code, child.returncode,
                                                      err.decode(errors="replace")[-2000:])


def _typed_by_kind(d):
    """``d``, called from compiled code, compiled for its arguments' kinds, never for a constant's value.

    Numba types a constant argument of a call from compiled code by its value (``Literal[int](0)``) and compiles
    the callee once more for each such value: ``examine(..., 0, 0, ...)`` was compiled twice over and the
    one-line ``_fail(res, CODE, ...)`` once for each of its 15 codes, 44 of 115 compiled versions in all and a
    large share of a cold start. ``get_call_template`` is where a call's argument types reach the dispatcher
    (``types.Dispatcher.get_call_type``); here they arrive as their kinds (``types.unliteral``), so every caller
    shares one version and the constants are converted to it, as a call from Python converts them."""
    plain = type(d).get_call_template

    def get_call_template(args, kws):
        return plain(d, tuple(types.unliteral(a) for a in args), {k: types.unliteral(v) for k, v in kws.items()})

    d.get_call_template = get_call_template
    return d


def njit(*args, **kwargs):
    """``numba.njit``, its cache (``cache=True``) in this code's own directory (``cache_dir``), compiled once for
    the kinds of its arguments whatever the constants a compiled caller passes (``_typed_by_kind``)."""
    if kwargs.get("cache"):
        cache_dir()
    made = numba.njit(*args, **kwargs)
    if isinstance(made, Dispatcher):
        return _typed_by_kind(made)
    return lambda f: _typed_by_kind(made(f))
