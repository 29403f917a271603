"""The house rules of the package layout, read from the source: no import circles (lazy
imports inside functions count too), no private name imported across modules, argparse
only in the command-line package, and the model module free of algorithms."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "skelmorph"


def _modules() -> dict[str, Path]:
    out = {}
    for f in SRC.rglob("*.py"):
        parts = f.relative_to(SRC.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]):
    """(imported module, imported name) of every skelmorph import in ``path``."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                full = f"{target}.{alias.name}"
                yield (full if full in modules else target), alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for target, _ in _imports(name, path, modules):
            if target in modules and target != name:
                graph[name].add(target)
    return graph


def test_no_import_circles():
    graph = _graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(trail[trail.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles[:3]


def test_no_private_name_crosses_modules():
    modules = _modules()
    crossing = [(name, target, imported)
                for name, path in modules.items()
                for target, imported in _imports(name, path, modules)
                if target.startswith("skelmorph") and target != name and imported
                and imported.startswith("_") and not imported.startswith("__")]
    assert not crossing, crossing


def test_argparse_only_in_the_cli_and_model_is_plain_data():
    modules = _modules()
    for name, path in modules.items():
        imported = {t for t, _ in _imports(name, path, modules)}
        if not name.startswith("skelmorph.cli"):
            assert "argparse" not in imported, name
    model_imports = {t for t, _ in _imports("skelmorph.model", modules["skelmorph.model"],
                                              modules) if t.startswith("skelmorph")}
    assert model_imports == set(), model_imports
