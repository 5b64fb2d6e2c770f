"""The source layout's rules, checked on the syntax tree: short functions and imports that only go down."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80


# Layer of each top-level part of the package, lowest first: a module may import its own layer and
# the ones below it, never one above (lazy imports inside functions included).
LAYERS = [
    {
        "_checks",
        "_optional",
        "_cli_util",
        "allocator",
        "cpu",
        "metrics",
        "data",
        "visualize",
        "losses",
        "adapt_losses",
        "memory",
        "geometry",
        "classical",
    },
    {"reference"},
    {"ops", "_C"},
    {"models"},
    {"scoring"},
    {"train", "evaluate", "predict", "demo", "bench", "export", "adapt", "adapt_cli", "openvino_backend"},
    {"commands"},
    {"cli", "__main__"},
]
LAYER_OF = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def _python_files(*folders: str):
    for folder in folders:
        yield from sorted((ROOT / folder).rglob("*.py"))


def _functions(tree: ast.AST, prefix: str = ""):
    """``(qualified name, node)`` of every function and method, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield prefix + node.name, node
            yield from _functions(node, prefix + node.name + ".")
        elif isinstance(node, ast.ClassDef):
            yield from _functions(node, prefix + node.name + ".")
        else:
            yield from _functions(node, prefix)


def _long_functions():
    out = {}
    for path in _python_files("ghoststereo", "tools"):
        rel = path.relative_to(ROOT).as_posix()
        for name, node in _functions(ast.parse(path.read_text(), rel)):
            lines = node.end_lineno - node.lineno + 1
            if lines > MAX_FUNCTION_LINES:
                out[(rel, name)] = lines
    return out


def test_no_function_over_80_lines_in_the_package_and_tools():
    long = _long_functions()
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them): {long}"


def test_the_length_check_sees_methods_and_nested_functions(tmp_path):
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    source = f"class A:\n    def long(self):\n{body}\n\n\ndef short():\n    def inner():\n        pass\n"
    found = {name: node.end_lineno - node.lineno + 1 for name, node in _functions(ast.parse(source))}
    assert found == {"A.long": MAX_FUNCTION_LINES + 1, "short": 3, "short.inner": 2}


def _part(module: str) -> str:
    """``ghoststereo.models.loading`` -> ``models``; the package itself -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: Path, module: str):
    """Every ``ghoststereo`` module ``path`` imports, at any depth of the file."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.split(".")[0] == "ghoststereo")
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            if base == "ghoststereo" or (base.split(".")[0] == "ghoststereo" and node.module is None):
                yield from (f"{base}.{a.name}" for a in node.names)
            elif base.split(".")[0] == "ghoststereo":
                yield base


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
    return ".".join(parts)


def test_every_part_of_the_package_has_a_layer():
    parts = {_part(_module_name(p)) for p in _python_files("ghoststereo")} - {""}
    assert parts - set(LAYER_OF) == set(), "give each new module or sub-package a layer in LAYERS"


def test_nothing_in_the_package_imports_upward():
    upward = []
    for path in _python_files("ghoststereo"):
        module = _module_name(path)
        if module == "ghoststereo":
            continue  # the package's own namespace re-exports from the layers
        mine = LAYER_OF[_part(module)]
        for target in _imports(path, module):
            theirs = LAYER_OF.get(_part(target))
            if theirs is not None and theirs > mine:
                upward.append(f"{module} -> {target}")
    assert not upward, f"imports that go up a layer ({[' < '.join(sorted(s)) for s in LAYERS]}): {upward}"


def test_the_commands_cli_registers_are_below_it():
    from ghoststereo import cli

    for name, module, _ in cli.COMMANDS:
        assert LAYER_OF[_part(module)] < LAYER_OF["cli"], (name, module)


@pytest.mark.parametrize(
    "source, expected",
    [
        ("import ghoststereo.models.loading", ["ghoststereo.models.loading"]),
        ("from ghoststereo import cli, ops", ["ghoststereo.cli", "ghoststereo.ops"]),
        ("def f():\n    from ghoststereo.train import Trainer", ["ghoststereo.train"]),
        ("from . import state", ["ghoststereo.train.state"]),
        ("import numpy", []),
    ],
)
def test_the_import_scan_finds_every_form(tmp_path, source, expected):
    path = tmp_path / "trainer.py"
    path.write_text(source)
    assert sorted(_imports(path, "ghoststereo.train.trainer")) == expected
