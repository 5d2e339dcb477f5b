"""The package's layers: imports run only downward, no private name crosses a module, modules stay small."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "stiffflop_mj"

# Lowest first; a module may import only from its own layer or lower ones. The edges are ordered too,
# so that they never import each other in a circle.
LAYERS: dict[str, int] = {
    "kinematics": 1,
    "physics": 2,
    "learning": 2,
    "transfer": 3,
    "viz": 4,
    "envs": 5,
    "experiments": 5,
    "calibration": 5,
    "teleop": 6,
    "cli": 7,
}
# learning knows nothing of robots: arrays in, arrays out.
FORBIDDEN: dict[str, set[str]] = {"learning": {"kinematics", "physics", "transfer"}, "kinematics": {"mujoco"}}
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _layer_of(path: Path) -> str | None:
    rel = path.relative_to(PACKAGE).parts
    return rel[0] if len(rel) > 1 else None


def _imports(tree: ast.AST) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every import in a module, nested ones included."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.module, [a.name for a in node.names], node.lineno))
        elif isinstance(node, ast.Import):
            found.extend((a.name, [], node.lineno) for a in node.names)
    return found


def _target_layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "stiffflop_mj" or len(parts) < 2:
        return None
    return parts[1]


def test_every_module_is_in_a_known_layer() -> None:
    layers = {_layer_of(p) for p in _modules()} - {None}
    assert layers <= set(LAYERS), f"packages without a layer: {sorted(layers - set(LAYERS))}"
    top = [p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py"]
    assert not top, f"modules outside any layer package: {top}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_downward_and_stay_public(path: Path) -> None:
    layer = _layer_of(path)
    tree = ast.parse(path.read_text(), filename=str(path))
    problems = []
    for module, names, line in _imports(tree):
        root = module.split(".")[0]
        if layer in FORBIDDEN and root in FORBIDDEN[layer]:
            problems.append(f"line {line}: {layer} imports {module}")
        target = _target_layer(module)
        if layer is not None and target in LAYERS and LAYERS[target] > LAYERS[layer]:
            problems.append(f"line {line}: {layer} (layer {LAYERS[layer]}) imports up into {module}")
        if layer in FORBIDDEN and target in FORBIDDEN[layer]:
            problems.append(f"line {line}: {layer} imports {module}")
        private = [n for n in names if n.startswith("_") and not n.startswith("__")]
        if private and module.startswith("stiffflop_mj"):
            problems.append(f"line {line}: private names {private} imported from {module}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("path", sorted(ROOT.glob("tests/*.py")) + sorted(ROOT.glob("experiments/*.py")),
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_scripts_and_tests_import_public_names_only(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    private = [
        f"line {line}: {n} from {m}"
        for m, names, line in _imports(tree)
        if m.startswith("stiffflop_mj")
        for n in names
        if n.startswith("_") and not n.startswith("__")
    ]
    assert not private, "\n".join(private)


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_modules_and_functions_stay_small(path: Path) -> None:
    text = path.read_text()
    n_lines = len(text.splitlines())
    assert n_lines <= MAX_MODULE_LINES, f"{n_lines} lines (max {MAX_MODULE_LINES})"
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
        for node in ast.walk(ast.parse(text))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"
