"""The package layout: imports run one way (README, Layout) and no module imports itself back through a cycle.

The checker reads every import statement (module level and inside functions) of the four installed packages with
`ast`, so lazy imports count too. `from pkg import name` is an edge to `pkg.name` when that is a module, else to
`pkg` (its `__init__`).
"""
from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"dhoi_bench": REPO / "dhoi_bench", "dhoi_bench.core": REPO / "core",
                "dhoi_bench.retarget": REPO / "retarget", "dhoi_bench.envs": REPO / "envs"}
FOUNDATION = {"errors", "files", "rotations", "trajectory", "state"}
# Rank of each `core` subpackage: a module may import its own subpackage and those of strictly lower rank.
CORE_RANK = {"": 0, "hand": 1, "physics": 2, "world": 2, "inputs": 3, "data": 3, "model": 4, "eval": 4}


def package_sources() -> dict[str, str]:
    """{dotted module name: source} of every module of the installed packages."""
    out: dict[str, str] = {}
    for pkg, root in PACKAGE_DIRS.items():
        for f in sorted(root.rglob("*.py")):
            rel = f.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if pkg == "dhoi_bench" and parts and parts[0] in ("core", "retarget", "envs"):
                continue
            out[".".join([pkg, *parts])] = f.read_text()
    return out


def _is_package(name: str, modules: dict[str, str]) -> bool:
    return any(m.startswith(name + ".") for m in modules)


def import_graph(modules: dict[str, str]) -> dict[str, set[str]]:
    """{module: internal modules it imports}."""
    graph: dict[str, set[str]] = {}
    for name, src in modules.items():
        edges: set[str] = set()
        base = name if _is_package(name, modules) else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level:
                    anchor = base.split(".")[: len(base.split(".")) - node.level + 1]
                    mod = ".".join(anchor + ([mod] if mod else []))
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in modules and t != name}
        graph[name] = edges
    return graph


def _core_part(module: str) -> str | None:
    """'' for the shared ground of core, the subpackage name below it, None outside core."""
    if not (module == "dhoi_bench.core" or module.startswith("dhoi_bench.core.")):
        return None
    rest = module.split(".")[2:]
    return "" if not rest or rest[0] in FOUNDATION else rest[0]


def layout_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import that breaks the README's direction rules, as 'importer -> imported (rule)'."""
    bad = []
    for src, dsts in graph.items():
        for dst in dsts:
            s, d = _core_part(src), _core_part(dst)
            unknown = [p for p in (s, d) if p is not None and p not in CORE_RANK]
            if unknown:
                bad.append(f"{src} -> {dst} (core/{unknown[0]} is not in the layout: add it to CORE_RANK and the README)")
            elif s is not None and d is None:
                bad.append(f"{src} -> {dst} (core imports nothing outside core)")
            elif s is not None and d is not None and d != s and CORE_RANK[d] >= CORE_RANK[s]:
                bad.append(f"{src} -> {dst} (core/{d or '.'} is not below core/{s or '.'})")
            elif src.startswith("dhoi_bench.retarget") and not (dst.startswith("dhoi_bench.retarget") or d is not None):
                bad.append(f"{src} -> {dst} (retarget imports only core and itself)")
            elif src.startswith("dhoi_bench.envs") and d is None and not dst.startswith(("dhoi_bench.envs",
                                                                                         "dhoi_bench.retarget")):
                bad.append(f"{src} -> {dst} (envs imports only core, retarget and itself)")
            elif (src.split(".")[:2] != ["dhoi_bench", "commands"] and src != "dhoi_bench.cli"
                  and dst.startswith("dhoi_bench.commands")):
                bad.append(f"{src} -> {dst} (only the CLI imports commands; libraries hold shared logic)")
    return sorted(bad)


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_imports_run_one_way():
    assert layout_violations(import_graph(package_sources())) == []


def test_no_import_cycles():
    assert import_cycles(import_graph(package_sources())) == []


@pytest.mark.parametrize("module, source, expected", [
    ("dhoi_bench.core.hand.tmp_bad", "from dhoi_bench.core.model import train\n", "is not below"),
    ("dhoi_bench.core.physics.tmp_bad", "def f():\n    from dhoi_bench.core.world import objects\n", "is not below"),
    ("dhoi_bench.core.hand.tmp_bad", "import dhoi_bench.retarget.ik\n", "nothing outside core"),
    ("dhoi_bench.retarget.tmp_bad", "from dhoi_bench.envs import relocate\n", "retarget imports only"),
    ("dhoi_bench.envs.tmp_bad", "from dhoi_bench import rl\n", "envs imports only"),
    ("dhoi_bench.leaderboard_tmp", "from dhoi_bench.commands import reconstruct\n", "only the CLI"),
])
def test_checker_catches_a_forbidden_import(module, source, expected):
    modules = package_sources()
    modules[module] = source
    found = [v for v in layout_violations(import_graph(modules)) if v.startswith(module + " ")]
    assert len(found) == 1 and expected in found[0]


def test_checker_catches_a_cycle():
    modules = package_sources()
    modules["dhoi_bench.core.rotations"] += "\nfrom dhoi_bench.core import trajectory_tmp\n"
    modules["dhoi_bench.core.trajectory_tmp"] = "from dhoi_bench.core.rotations import skew\n"
    assert ["dhoi_bench.core.rotations", "dhoi_bench.core.trajectory_tmp"] in import_cycles(import_graph(modules))


DOC_NAME = re.compile(r"dhoi_bench(?:\.\w+)+")


@pytest.mark.parametrize("doc", ["README.md", "notes/CONTRACTS.md"])
def test_documented_names_import(doc):
    """Every `dhoi_bench.x.y` a document names is a module or an attribute of one."""
    names = sorted(set(DOC_NAME.findall((REPO / doc).read_text())))
    assert names
    missing = []
    for name in names:
        mod, attr = name, None
        while True:
            try:
                obj = importlib.import_module(mod)
                break
            except ModuleNotFoundError:
                mod, _, tail = mod.rpartition(".")
                attr = tail if attr is None else f"{tail}.{attr}"
        for part in (attr.split(".") if attr else []):
            if not hasattr(obj, part):
                missing.append(name)
                break
            obj = getattr(obj, part)
    assert missing == []
