"""The house's layers run one way: math, configuration, wire contract, processes, tools.

Every module's imports (deferred ones inside functions included) are read with ``ast``; an
import of a higher layer, an import cycle, or a runtime module importing ``nhfleet`` fails
the test, naming both modules.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "net", "bridge", "nhfleet")

#: Layer of each module, by dotted-name prefix (the longest prefix wins).
LAYERS: dict[str, int] = {
    # 0: the math, and leaf helpers that import nothing of the project
    "agents.errors": 0, "net.checks": 0, "agents.plant": 0, "agents.chained": 0, "agents.libm": 0,
    "agents.law": 0, "agents.plant_integrator": 0, "agents.sampled": 0, "agents.cstep": 0,
    "agents._cstep": 0, "net.graph": 0, "net.links": 0, "agents": 0, "net": 0,
    # 1: the scenario and runtime configuration
    "net.config": 1,
    # 2: the wire contract, Zenoh session helpers, the pure lockstep core
    "net.wire": 2, "net.keys": 2, "net.messages": 2, "net.session": 2, "net.lifecycle": 2,
    "net.scheduling": 2, "net.lockstep": 2, "net.estop": 2, "net.router_link": 2,
    # 3: the processes
    "agents.process": 3, "agents.forkserver": 3, "agents.checkpoint": 3, "net.emulator": 3,
    "agents.periods": 3, "agents.reporting": 3, "agents.rejoin": 3, "agents.feedback": 3,
    "net.emulator_lockstep": 3, "net.emulator_realtime": 3, "net.emulator_stats": 3,
    "net.router": 3,
    "nhfleet.recorder": 3,
    "nhfleet.runfiles": 3, "bridge": 3,
    # 4: tools and the CLI
    "nhfleet": 4,
}
NAMES = {0: "math", 1: "configuration", 2: "wire contract", 3: "processes", 4: "tools/CLI"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _layer(module: str) -> int:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[best]


def _short(name: str) -> str:
    """The folder-relative name of a module: ``nhfleet.agents.law`` -> ``agents.law``.

    The wheel installs agents/, net/ and bridge/ as ``nhfleet.agents`` etc. (one import
    namespace); the layer table names them by their folders, as the README does.
    """
    for pkg in ("agents", "net", "bridge"):
        if name == f"nhfleet.{pkg}" or name.startswith(f"nhfleet.{pkg}."):
            return name[len("nhfleet."):]
    return name


def _imported_name(module: str) -> str:
    """The importable name of a module of the table: ``agents.law`` -> ``nhfleet.agents.law``."""
    return module if module.startswith("nhfleet") else f"nhfleet.{module}"


def _imports(path: Path, known: set[str]) -> set[str]:
    """Project modules imported by the file (resolved to the longest known module)."""
    tree = ast.parse(path.read_text(), str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            parts = _short(name).split(".")
            while parts and ".".join(parts) not in known:
                parts.pop()
            if parts:
                found.add(".".join(parts))
    return found


MODULES = _modules()
GRAPH = {m: _imports(p, set(MODULES)) - {m} for m, p in MODULES.items()}


def test_every_module_has_a_layer() -> None:
    for m in MODULES:
        assert any(m == p or m.startswith(p + ".") for p in LAYERS), m


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_only_run_downward(module: str) -> None:
    mine = _layer(module)
    for dep in sorted(GRAPH[module]):
        # a package's __init__ re-exporting its own modules is not an upward import
        if module != dep.rsplit(".", 1)[0] or not MODULES[module].name == "__init__.py":
            assert _layer(dep) <= mine, (
                f"{module} ({NAMES[mine]}) imports {dep} ({NAMES[_layer(dep)]}): "
                "imports must run math -> configuration -> wire -> processes -> tools")
        if module.split(".")[0] in ("agents", "net", "bridge"):
            assert not dep.startswith("nhfleet"), f"{module} imports {dep}"


def test_no_import_cycle() -> None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH[m]):
            # a package importing its submodules and a submodule importing its package's
            # siblings is how __init__ re-exports work: only module-to-module edges count
            if MODULES[d].name == "__init__.py" and m.startswith(d + "."):
                continue
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


@pytest.mark.parametrize("module, banned", [
    ("net.config", ("zenoh", "matplotlib", "scipy.integrate")),
    ("net.wire", ("zenoh", "matplotlib")),
    ("net.lockstep", ("zenoh", "matplotlib")),
    ("nhfleet.check", ("zenoh", "matplotlib")),
    ("nhfleet.compose", ("zenoh", "matplotlib")),
    ("agents.process", ("matplotlib", "sympy")),
    ("nhfleet.cli", ("zenoh", "matplotlib", "scipy")),
])
def test_importing_a_layer_pulls_in_only_what_it_needs(module: str, banned: tuple[str, ...]
                                                       ) -> None:
    code = (f"import sys, {_imported_name(module)}; "
            f"bad = [m for m in {banned!r} if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, check=True).stdout.strip()
    assert out == "", f"importing {module} imports {out}"
