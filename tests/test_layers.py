"""The architecture, as the imports show it: each layer imports only from the
layers below it, and the product holds no generated or foreign-function code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "agent", "simhub", "swarmloc")

# Lowest first. A module may import from its own layer and from those before it.
LAYERS = (
    "swarmloc",  # the package root: its version only
    "protocol",
    "agent",
    "simhub",
    "swarmloc.eval",
    "swarmloc.viz",
    "swarmloc.launch",
    "swarmloc.cli",
)


def layer_of(module: str) -> int:
    """The index in LAYERS of the longest layer name that ``module`` is, or is inside."""
    best = -1
    for i, name in enumerate(LAYERS):
        if (module == name or module.startswith(name + ".")) and (best < 0 or len(name) > len(LAYERS[best])):
            best = i
    if best < 0:
        raise AssertionError(f"{module} belongs to no layer")
    return best


def product_modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out.append((".".join(parts[:-1] if parts[-1] == "__init__" else parts), path))
    return out


def imports_of(path: Path, module: str) -> list[str]:
    """Every module of ours that ``path`` imports, at any depth of its code."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: -node.level] if not path.name == "__init__.py" else module.split(".")
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append(name)
            found += [f"{name}.{a.name}" for a in node.names]  # `from swarmloc import launch` names a module
    return [n for n in found if n.split(".")[0] in PACKAGES]


def test_every_product_module_belongs_to_a_layer():
    modules = product_modules()
    assert len(modules) > 30
    for module, _ in modules:
        layer_of(module)


def test_no_module_imports_from_a_layer_above_its_own():
    wrong = []
    known = {m for m, _ in product_modules()}
    for module, path in product_modules():
        mine = layer_of(module)
        for name in imports_of(path, module):
            # `from pkg import name` also lists pkg.name, which may be a function, not a module.
            if name not in known and name.rsplit(".", 1)[0] in known and "." in name:
                name = name.rsplit(".", 1)[0]
            if layer_of(name) > mine:
                wrong.append(f"{module} imports {name} ({LAYERS[layer_of(name)]} is above {LAYERS[mine]})")
    assert wrong == []


def test_the_check_sees_an_import_from_above(tmp_path):
    """The rule can fail: an agent module that imports the launcher is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("from swarmloc.launch.swarm import run_swarm\n")
    assert layer_of(imports_of(bad, "agent.bad")[0]) > layer_of("agent.bad")


@pytest.mark.parametrize("banned", ["exec", "eval", "compile"])
def test_the_product_runs_no_generated_code(banned):
    calls = []
    for module, path in product_modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == banned:
                calls.append(f"{module}:{node.lineno}")
    assert calls == []


def test_the_product_uses_no_foreign_function_interface():
    found = [module for module, path in product_modules()
             if any(n in ("ctypes", "cffi") for n in imports_of_any(path))]
    assert found == []


def imports_of_any(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.append(node.module.split(".")[0])
    return names


def test_no_module_imports_a_private_name_of_another():
    wrong = []
    for module, path in product_modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
                wrong += [f"{module} imports {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and a.name != "__version__"]
    assert wrong == []


def test_an_agent_off_the_pairwise_rule_starts_without_numpy():
    """What ``swarmloc agent`` imports holds no numpy (only the pairwise rule's maths
    needs it, imported where that rule runs): each agent process starts about 0.1 s
    sooner and 11 MB smaller, which a team of 50 on one machine feels."""
    import subprocess
    import sys

    code = ("import sys, swarmloc.cli, agent.process; swarmloc.cli.build_parser(); "
            "sys.exit(1 if 'numpy' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=60).returncode == 0
