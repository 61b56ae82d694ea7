"""The house's structure keeps itself: every import of the package code (lazy ones inside functions too)
runs downhill through the layers, no role imports another, and no modules import each other in a circle.
Every folder installs under the one namespace (wire/ as mavswarm.wire, agent/ as mavswarm.agent, ...), and
nothing imports it by its bare folder name.

    cli         mavswarm/cli.py, mavswarm/__main__.py, mavswarm/api.py     imported by nothing of ours (but the facade)
    deploy      deploy/                                                    launching, hosts, in-process harness
    roles       world/  agent/  vehicle/  recorder/                        side by side, none imports another
    perception  perception/                                                detector, circle pose, images
    config      mavswarm/scenario.py, params.py, camera.py, env.py, ...   what every process reads
    wire        wire/                                                      messages, keys, MAVLink, frames, Foxglove

The one exception, the facade: ``mavswarm/__init__.py`` hands out the Python API's names (``mavswarm.run``)
by loading ``mavswarm.api`` on first use (PEP 562's module ``__getattr__``), an import inside a function that
nothing below the API ever runs. It is allowed as that import only, and held to being lazy.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import ROOT

# The folders, each installed as mavswarm.<folder> (pyproject's package-dir); mavswarm/ itself is the configuration
# and, on top, the CLI.
PACKAGES = ("wire", "mavswarm", "perception", "agent", "world", "vehicle", "recorder", "deploy")
ROLES = ("agent", "world", "vehicle", "recorder")
CLI = {"mavswarm.cli", "mavswarm.__main__", "mavswarm.api"}
FACADE = ("mavswarm", "mavswarm.api")  # (importer, imported): the package's lazy re-export of the API


def package(module: str) -> str:
    """The folder a module of ours lives in: mavswarm.agent.core -> agent, mavswarm.scenario -> mavswarm."""
    parts = module.split(".")
    return parts[1] if parts[0] == "mavswarm" and len(parts) > 1 and parts[1] in PACKAGES else parts[0]


def layer(module: str) -> int:
    if module.split(".")[0] != "mavswarm":
        return -1
    if module in CLI:
        return 5
    top = package(module)
    return {"wire": 0, "mavswarm": 1, "perception": 2, "deploy": 4}.get(top, 3 if top in ROLES else -1)


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT)
            if rel.parts[:2] == ("wire", "gen"):  # protoc's output
                continue
            name = ".".join(rel.with_suffix("").parts).removesuffix(".__init__")
            out[name if pkg == "mavswarm" else f"mavswarm.{name}"] = f
    return out


def imports(path: Path, *, top_level_only: bool = False) -> list[tuple[str, int]]:
    """Every module of ours that ``path`` imports, with the line (``from pkg import mod`` names the module);
    ``top_level_only``: those outside any function."""
    mods = modules()
    out = []
    tree = ast.parse(path.read_text(), str(path))
    nodes = ast.walk(tree)
    if top_level_only:
        inner = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) for n in ast.walk(f)}
        nodes = (n for n in ast.walk(tree) if id(n) not in inner)
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] in PACKAGES]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.split(".")[0] in PACKAGES:
            subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in mods]
            out += [(m, node.lineno) for m in subs] or [(node.module, node.lineno)]
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    g: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        for target, _ in imports(path):
            while target not in mods and "." in target:  # mavswarm.wire.gen.mavswarm.v1.messages_pb2 -> mavswarm.wire
                target = target.rsplit(".", 1)[0]
            if target in mods and target != m and (m, target) != FACADE:
                g[m].add(target)
    return g


def test_the_facade_loads_the_api_lazily_and_is_the_only_exception():
    """``mavswarm/__init__.py`` imports the API inside its ``__getattr__`` only: importing any layer of the
    package (which runs ``mavswarm/__init__``) never loads the launcher."""
    init = modules()["mavswarm"]
    assert "mavswarm.api" in [t for t, _ in imports(init)]
    assert "mavswarm.api" not in [t for t, _ in imports(init, top_level_only=True)]


def test_every_module_of_ours_has_a_layer():
    assert [m for m in modules() if layer(m) < 0] == []


def test_imports_run_only_downhill_and_no_role_imports_another():
    bad = []
    for m, path in modules().items():
        for target, line in imports(path):
            if (m, target) == FACADE:
                continue  # held to being lazy by its own test
            if layer(target) < 0:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}, outside the mavswarm namespace")
            elif layer(target) > layer(m):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target} (layer {layer(target)} above {layer(m)})")
            elif layer(m) == layer(target) == 3 and package(m) != package(target):
                bad.append(f"{path.relative_to(ROOT)}:{line}: role {package(m)} imports role {target}")
            elif target in CLI and m not in CLI:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports the CLI")
    assert bad == []


def test_no_modules_import_each_other_in_a_circle():
    g = graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert circles == []


def test_the_checker_sees_a_role_importing_another_and_a_lazy_upward_import(tmp_path):
    """The checker itself: a lazy import inside a function is read, and each kind of fault is named."""
    f = tmp_path / "probe.py"
    f.write_text("def f():\n    from mavswarm.deploy.launcher import main\n    import mavswarm.agent.core\n    import world.sim\n")
    found = imports(f)
    assert ("mavswarm.deploy.launcher", 2) in found and ("mavswarm.agent.core", 3) in found and ("world.sim", 4) in found
    assert layer("mavswarm.deploy.launcher") > layer("mavswarm.world.sim")
    assert layer("mavswarm.agent.core") == layer("mavswarm.world.sim") == 3
    assert package("mavswarm.agent.core") != package("mavswarm.world.sim")
    assert layer("world.sim") < 0  # a bare folder name is outside the namespace


def test_every_package_of_ours_is_in_the_wheel():
    """pyproject lists the packages the wheel installs (each folder as mavswarm.<folder>): one left out — a new
    subpackage such as wire/flavours — works in the editable tree and is missing from every real install."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {m for m, path in modules().items() if path.name == "__init__.py"}
    found |= {"mavswarm.wire.gen", "mavswarm.wire.gen.mavswarm", "mavswarm.wire.gen.mavswarm.v1"}  # protoc's output
    assert found == listed
