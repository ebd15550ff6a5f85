"""The import graph of ``pipeline``: no cycle, one direction, no private name across modules.

Every module is read with ``ast`` and every import counts, also those inside functions (a lazy
import hides a cycle from the interpreter, not from the design). Rules (STYLE.md, "Dependencies
point one way"):

- no import cycle among ``pipeline``'s modules;
- ``pipeline`` imports ``synth`` and ``benchmarks`` only from its command-line layer
  (``pipeline/cli/``), which wires them up;
- no module imports a leading-underscore name from another module;
- package ``__init__`` files hold no imports (importing ``pipeline.a.b`` runs them first).
"""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules(package: str) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((ROOT / package).rglob("*.py"))}


def _imports(path: Path, known: set[str]) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) of every import in the file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.extend((a.name, "", node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in known:  # ``from pipeline.so2 import fl``: the submodule itself
                    out.append((sub, "", node.lineno))
                else:
                    out.append((node.module, a.name, node.lineno))
    return out


MODULES = _modules("pipeline")
KNOWN = set(MODULES) | set(_modules("synth")) | set(_modules("benchmarks"))


def _graph() -> nx.DiGraph:
    g = nx.DiGraph()
    for name, path in MODULES.items():
        g.add_node(name)
        for mod, _, line in _imports(path, KNOWN):
            if mod in MODULES and mod != name:
                g.add_edge(name, mod, line=line)
    return g


def test_the_checker_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from pipeline.so2.estimate import estimate_network\n")
    assert _imports(src, KNOWN) == [("pipeline.so2.estimate", "estimate_network", 2)]


def test_no_import_cycle():
    cycles = list(nx.simple_cycles(_graph()))
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c + c[:1]) for c in cycles)


def test_synth_and_benchmarks_only_from_the_cli_layer():
    bad = []
    for name, path in MODULES.items():
        if name.startswith("pipeline.cli"):
            continue
        for mod, _, line in _imports(path, KNOWN):
            if mod.split(".")[0] in ("synth", "benchmarks"):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", ["pipeline", "synth", "benchmarks"])
def test_no_private_name_imported_from_another_module(package):
    bad = []
    for path in _modules(package).values():
        for mod, name, line in _imports(path, KNOWN):
            if name.startswith("_") and name != "__version__" and mod.split(".")[0] in (
                "pipeline",
                "synth",
                "benchmarks",
            ):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {mod}.{name}")
    assert not bad, "\n".join(bad)


def test_package_init_files_import_nothing():
    bad = [
        str(p.relative_to(ROOT))
        for name, p in MODULES.items()
        if p.name == "__init__.py" and name != "pipeline" and _imports(p, KNOWN)
    ]
    assert not bad, bad


def test_every_folder_of_pipeline_is_a_package():
    missing = [
        str(d.relative_to(ROOT))
        for d in (ROOT / "pipeline").rglob("*")
        if d.is_dir() and d.name != "__pycache__" and not (d / "__init__.py").exists()
    ]
    assert not missing, missing
