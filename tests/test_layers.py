"""The package's layers import only downward, and no two modules import each other.

The order is the one the packages' ``__init__.py`` docstrings and docs/architecture.md
state. Imports are read from the source (``ast``), function-local ones included, since
a lazy import is still a dependency; ``if TYPE_CHECKING:`` imports count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Lowest first. A module may import its own layer and any layer before it.
LAYERS: list[tuple[str, ...]] = [
    ("firmware_iface",),
    ("sim_hw",),  # beside fleet, not under it: see SIM_HW_USERS
    ("fleet", "fleet.errors"),  # the package face (__version__) and the exception tree
    ("fleet.config",),
    ("fleet.control",),
    ("fleet.analysis",),  # models the control code, so it sits above it
    ("fleet.report", "fleet.security"),
    ("fleet.net",),
    ("fleet.recording",),
    ("fleet.runtime",),
    ("fleet.ops",),
    ("fleet.cli",),
]


# The emulator stands beside the fleet's stack: only the command that starts it imports
# it, so a robot's agent never loads emulator code; and it imports nothing of fleet's.
SIM_HW_USERS = ("sim_hw", "fleet.cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> int:
    best, best_len = -1, -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best_len:
                best, best_len = i, len(name)
    return best


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            # ``from fleet.analysis import stability`` imports the submodule
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {m for m in found if _layer(m) >= 0}


def _sources() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for package in ("fleet", "firmware_iface", "sim_hw"):
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_name(path)] = path
    return out


SOURCES = _sources()


def _project_module(name: str) -> str | None:
    """The project module an import names (``fleet.x.Y`` -> ``fleet.x`` if Y is a name)."""
    while name:
        if name in SOURCES:
            return name
        name = name.rpartition(".")[0]
    return None


def test_every_module_belongs_to_a_layer() -> None:
    assert all(_layer(m) >= 0 for m in SOURCES), [m for m in SOURCES if _layer(m) < 0]


@pytest.mark.parametrize("module", sorted(SOURCES))
def test_imports_run_downward(module: str) -> None:
    own = _layer(module)
    upward = sorted(
        target
        for name in _imports(SOURCES[module])
        if (target := _project_module(name)) is not None and _layer(target) > own
    )
    assert not upward, f"{module} (layer {own}) imports {upward} from above it"


@pytest.mark.parametrize("module", sorted(SOURCES))
def test_only_the_cli_imports_the_emulator(module: str) -> None:
    targets = {t for n in _imports(SOURCES[module]) if (t := _project_module(n))}
    if module.startswith("sim_hw"):
        assert all(t.startswith(("sim_hw", "firmware_iface")) for t in targets), targets
    elif not module.startswith(SIM_HW_USERS):
        assert not any(t.startswith("sim_hw") for t in targets), targets


def test_no_import_circles() -> None:
    graph = {
        m: {t for n in _imports(p) if (t := _project_module(n)) and t != m and t != "fleet"}
        for m, p in SOURCES.items()
    }
    seen: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, stack: list[str]) -> bool:
        seen[node] = 1
        for nxt in sorted(graph[node]):
            if seen.get(nxt) == 1:
                cycle.extend([*stack[stack.index(nxt):], nxt])
                return True
            if nxt not in seen and visit(nxt, [*stack, nxt]):
                return True
        seen[node] = 2
        return False

    for start in sorted(graph):
        if start not in seen and visit(start, [start]):
            break
    assert not cycle, " -> ".join(cycle)
