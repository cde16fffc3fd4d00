"""The project's layering: which package may import which, and no import cycles.

Every import counts, also one deferred into a function: a cycle broken only by deferring an
import is still a cycle. The graph is read from the source with `ast`, nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("slfm_cli", "tasks", "protocols")

# Layer of a module (by its dotted name) and the layers it may import, bottom to top.
LAYERS = {
    "core": {"core"},
    "tasks": {"core", "tasks"},
    "protocols": {"core", "tasks", "protocols"},
    "report": {"core", "tasks", "protocols", "report"},
    "cli": {"core", "tasks", "protocols", "report", "cli"},
}


def layer_of(module: str) -> str:
    if module.startswith("slfm_cli.core"):
        return "core"
    if module.startswith("slfm_cli.report"):
        return "report"
    if module.startswith("slfm_cli"):
        return "cli"
    return module.split(".")[0]


def modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def import_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    """module -> the project's modules it imports (a package's `__init__` counts as the package)."""
    mods = modules(root, packages)
    graph: dict[str, set[str]] = {name: set() for name in mods}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                # `from pkg import mod` imports the module; `from mod import name`, the module itself
                candidates = [f"{target}.{alias.name}" if f"{target}.{alias.name}" in mods else target
                              for alias in node.names]
            elif isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            else:
                continue
            graph[name] |= {c for c in candidates if c in mods and c != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles():
    assert cycles(import_graph(ROOT)) == []


def test_every_import_respects_the_layers():
    wrong = [f"{module} ({layer_of(module)}) imports {target} ({layer_of(target)})"
             for module, targets in import_graph(ROOT).items() for target in sorted(targets)
             if layer_of(target) not in LAYERS[layer_of(module)]]
    assert wrong == []


def test_the_reports_are_one_package_with_one_entry():
    mods = modules(ROOT)
    assert not [m for m in mods if m.startswith("slfm_cli.report_")]
    assert {"slfm_cli.report.common", "slfm_cli.report.loading", "slfm_cli.report.crossing",
            "slfm_cli.report.avoiding", "slfm_cli.report.mi", "slfm_cli.report.protocol",
            "slfm_cli.report.sources", "slfm_cli.report.pusht", "slfm_cli.report.control"} <= set(mods)
    # the command line reaches the reports through the package's entry alone
    cli_imports = import_graph(ROOT)["slfm_cli.cli"]
    assert {m for m in cli_imports if m.startswith("slfm_cli.report")} == {"slfm_cli.report"}


def _plant(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_cycle_hidden_in_a_function(tmp_path):
    _plant(tmp_path, {
        "tasks/__init__.py": "",
        "tasks/a.py": "from tasks.b import x\n",
        "tasks/b.py": "x = 1\ndef f():\n    from tasks import a\n    return a\n",
        "tasks/c.py": "from . import b\n",
    })
    graph = import_graph(tmp_path, ("tasks",))
    assert graph["tasks.c"] == {"tasks.b"}
    assert cycles(graph) == [["tasks.a", "tasks.b"]]


@pytest.mark.parametrize(("module", "target", "allowed"), [
    ("slfm_cli.core.policy", "tasks.avoiding", False),
    ("slfm_cli.core.train", "slfm_cli.report", False),
    ("tasks.avoiding", "protocols.deploy", False),
    ("protocols.deploy", "slfm_cli.cli", False),
    ("slfm_cli.report.avoiding", "tasks.avoiding", True),
    ("slfm_cli.cli", "slfm_cli.report", True),
])
def test_the_layer_rule_on_single_edges(module, target, allowed):
    assert (layer_of(target) in LAYERS[layer_of(module)]) is allowed
