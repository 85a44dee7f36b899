"""The package's import graph: no circles, and no room imports a room above it.

Rooms and their order (lower rooms never import higher ones; rooms of one level may import
each other as long as no circle forms). The order follows DESIGN.md's layers, except that
``rig`` sits above ``evaluation``: its deploy loop loads policies and scores a run with the
one metrics module.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "physafe"
LEVELS = {
    "io": 0, "dynamics": 0,
    "envs": 1,
    "identification": 2, "ppo": 2, "safety": 2, "shield": 2, "controllers": 2,
    "config": 3,
    "training": 4, "sb3": 4,
    "evaluation": 5,
    "rig": 6,
    "reporting": 7,
    "studies": 8,
    "cli": 9, "__init__": 9, "__main__": 9, "experiments": 9,
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path, known: set[str]) -> set[str]:
    """Every physafe module ``path`` imports, at any depth of its code (lazy imports too)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name in known:
                found.add(name)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports_of(p, known) - {m} for m, p in mods.items()}


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one member (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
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
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_circle_and_an_upward_import():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    assert room("physafe.training.trainer") == "training" and room("physafe") == "__init__"
    assert LEVELS[room("physafe.studies.runner")] > LEVELS[room("physafe.evaluation.metrics")]


def test_every_room_has_a_level():
    rooms = {room(m) for m in modules()}
    assert rooms <= set(LEVELS), f"rooms without a level: {sorted(rooms - set(LEVELS))}"


def test_no_import_circle_between_modules():
    found = cycles(graph())
    assert not found, f"import circles: {found}"


def test_no_import_circle_between_rooms():
    edges: dict[str, set[str]] = {}
    for m, targets in graph().items():
        edges.setdefault(room(m), set()).update(room(t) for t in targets if room(t) != room(m))
    found = cycles(edges)
    assert not found, f"circles between rooms: {found}"


def test_no_room_imports_a_higher_room():
    upward = sorted(
        f"{m} -> {t}" for m, targets in graph().items() for t in targets
        if LEVELS[room(t)] > LEVELS[room(m)])
    assert not upward, "imports from a lower room into a higher one:\n" + "\n".join(upward)


def test_every_name_imported_from_physafe_exists():
    """Every ``from physafe... import name`` in the package, the tests and the benchmarks
    names something that exists (a moved or renamed name fails here, not at run time)."""
    import importlib
    import warnings

    root = PACKAGE.parent
    files = [*PACKAGE.rglob("*.py"), *(root / "tests").rglob("*.py"),
             *(root / "bench").glob("*.py")]
    missing = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for path in files:
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if not (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                        and node.module.split(".")[0] == "physafe"):
                    continue
                module = importlib.import_module(node.module)
                for alias in node.names:
                    if hasattr(module, alias.name):
                        continue
                    try:
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except ImportError:
                        missing.append(f"{path.relative_to(root)}:{node.lineno}: "
                                       f"{node.module}.{alias.name}")
    assert not missing, "imported names that do not exist:\n" + "\n".join(missing)
