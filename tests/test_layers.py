"""The layers the package's folders carry (docs/design.md#layers), checked on the source's AST.

Bottom to top: ``core`` < ``model`` < ``envs`` < ``learn`` < ``runs`` < ``evaluate`` | ``deploy`` <
``training`` < ``cli``. A module imports from its own package and the layers below it only, never
from above (an upward arrow) nor from the other package of its layer (``evaluate`` and ``deploy``
stand side by side), never through the old flat paths (``ddpg_jax._compat``), and no imports go in
a cycle. Every import counts, those inside functions too. Also here: every package is in
pyproject's list (so ``pip install .`` ships it), no module is over 800 lines, an import inside a
function says why in a comment, and the old paths are the same modules as the new ones.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import subprocess
import tomllib
from pathlib import Path

import pytest

from ddpg_jax import _compat

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ddpg_jax"
LAYERS = (("core",), ("model",), ("envs",), ("learn",), ("runs",), ("evaluate", "deploy"), ("training",), ("cli",))
"""The packages of ddpg_jax, bottom layer first (docs/design.md states the same)."""
RANK = {package: rank for rank, layer in enumerate(LAYERS) for package in layer}
ROOT = "ddpg_jax"
ROOT_RANK = RANK["envs"]
"""``import ddpg_jax`` (its ``__version__``) counts as the envs layer: the package's ``__init__`` imports core and envs."""
MAX_LINES = 800


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules() -> dict[str, Path]:
    """Every module of ddpg_jax by name (a package by its ``__init__``)."""
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def resolve(name: str, known: set[str]) -> str:
    """The module an imported name is: itself, or the nearest enclosing module (an attribute's)."""
    while name not in known and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def imports_of(path: Path, known: set[str]) -> list[tuple[str, int]]:
    """(module, line) of every ddpg_jax import in ``path``, at any depth (relative ones resolved)."""
    tree = ast.parse(path.read_text())
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name == ROOT or name.startswith(ROOT + "."):
                found.append((name, node.lineno))
    return [(n if n in _compat.MOVED else resolve(n, known), line) for n, line in found]


def import_graph() -> dict[str, list[tuple[str, int]]]:
    modules = package_modules()
    known = set(modules)
    return {name: imports_of(path, known) for name, path in modules.items()}


def layer_of(module: str) -> tuple[str, int]:
    """(package, rank) of a module of ddpg_jax."""
    if module == ROOT:
        return ROOT, ROOT_RANK
    package = module.split(".")[1]
    return package, RANK[package]


def violations(graph: dict[str, list[tuple[str, int]]]) -> list[str]:
    """Every import that goes up a layer, across to the other package of a layer, or through an old path."""
    out = []
    for source, targets in graph.items():
        if source in (ROOT, f"{ROOT}._compat"):
            continue  # the package's entry: its imports are checked against ROOT_RANK below
        src_pkg, src_rank = layer_of(source)
        for target, line in targets:
            if target in _compat.MOVED:
                out.append(f"{source}:{line} imports the old path {target} (now {_compat.MOVED[target]})")
                continue
            if target in (ROOT, f"{ROOT}._compat") and target != ROOT:
                out.append(f"{source}:{line} imports {target}")
                continue
            dst_pkg, dst_rank = layer_of(target)
            if dst_rank > src_rank:
                out.append(f"{source}:{line} imports {target}: up from {src_pkg} to {dst_pkg}")
            elif dst_rank == src_rank and dst_pkg != src_pkg:
                out.append(f"{source}:{line} imports {target}: across from {src_pkg} to {dst_pkg}, which share a layer")
    for target, line in graph.get(ROOT, []):
        if target != f"{ROOT}._compat" and layer_of(target)[1] > ROOT_RANK:
            out.append(f"{ROOT}/__init__.py:{line} imports {target}, above the rank it counts as")
    return out


def cycles(graph: dict[str, list[tuple[str, int]]]) -> list[list[str]]:
    """The import cycles among the modules of ``graph`` (each as its modules in order)."""
    found, state, stack = [], {}, []

    def visit(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for target, _ in graph.get(node, []):
            if target not in graph or target == node:
                continue
            if state.get(target) == "open":
                found.append(stack[stack.index(target) :] + [target])
            elif target not in state:
                visit(target)
        stack.pop()
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node)
    return found


# ------------------------------------------------------------------------------------------------ the rules
def test_every_module_sits_in_a_layer():
    flat = [
        name
        for name, path in package_modules().items()
        if path.parent == PACKAGE and path.name != "__init__.py" and name != f"{ROOT}._compat"
    ]
    assert flat == [], f"modules outside the layers' packages: {flat}"
    packages = {name.split(".")[1] for name in package_modules() if name.count(".") >= 1} - {"_compat"}
    assert packages == set(RANK), f"packages without a layer, or layers without a package: {packages ^ set(RANK)}"


def test_no_import_goes_up_across_or_through_an_old_path():
    assert violations(import_graph()) == []


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_the_checks_catch_an_upward_import_a_sideways_one_an_old_path_and_a_cycle():
    graph = {
        "ddpg_jax.model.robot": [("ddpg_jax.learn.trainer", 3)],
        "ddpg_jax.evaluate.rollout": [("ddpg_jax.deploy.export", 5), ("ddpg_jax.export", 6), ("ddpg_jax.runs.rundir", 7)],
        "ddpg_jax.learn.a": [("ddpg_jax.learn.b", 1)],
        "ddpg_jax.learn.b": [("ddpg_jax.learn.a", 1)],
    }
    found = violations(graph)
    assert len(found) == 3 and "up from model to learn" in found[0] and "across from evaluate to deploy" in found[1]
    assert "old path ddpg_jax.export" in found[2]
    assert cycles(graph) == [["ddpg_jax.learn.a", "ddpg_jax.learn.b", "ddpg_jax.learn.a"]]


def test_design_doc_states_the_layers():
    text = " ".join((REPO / "docs" / "design.md").read_text().split())
    drawn = " < ".join(" | ".join(f"`{p}`" for p in layer) for layer in LAYERS)
    assert drawn in text, f"docs/design.md should state the layers as: {drawn}"


def test_pyproject_lists_every_package():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    packages = {module_name(p.parent / "__init__.py") for p in PACKAGE.rglob("__init__.py")}
    assert packages - listed == set(), "pyproject.toml's [tool.setuptools] packages misses these (pip install . would too)"


def test_git_keeps_every_module():
    """No module of the package is git-ignored (``runs/`` and ``realtime/``, the commands' outputs, name
    two packages too), so a clone, and ``pip install .`` from it, has every one."""
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    files = [str(p.relative_to(REPO)) for p in sorted(PACKAGE.rglob("*.py"))]
    out = subprocess.run(["git", "check-ignore", "--no-index", *files], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == []


def test_no_module_is_over_800_lines():
    long = {name: n for name, path in package_modules().items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_an_import_inside_a_function_says_why():
    """Imports are at the top of modules; one inside a function (a heavy or optional dependency kept
    lazy, or a command's --help kept fast) has a comment on its line, on the line above its group of
    imports, or on another line of the group."""
    silent = []
    for name, path in package_modules().items():
        lines = path.read_text().splitlines()
        nested = sorted(
            {
                i
                for node in ast.walk(ast.parse(path.read_text()))
                if isinstance(node, (ast.Import, ast.ImportFrom)) and node.col_offset > 0
                for i in range(node.lineno - 1, node.end_lineno)
            }
        )
        groups: list[list[int]] = []
        for i in nested:
            if groups and i - groups[-1][-1] <= 2 and all(not lines[k].strip() or k in nested for k in range(groups[-1][-1] + 1, i)):
                groups[-1].append(i)
            else:
                groups.append([i])
        for group in groups:
            above = lines[group[0] - 1] if group[0] > 0 else ""
            if "#" not in above and not any("#" in lines[i] for i in group):
                silent.append(f"{path.relative_to(REPO)}:{group[0] + 1}: {lines[group[0]].strip()}")
    assert silent == []


def test_old_paths_are_the_same_modules():
    for old, new in _compat.MOVED.items():
        if new == "ddpg_jax.deploy.export" and importlib.util.find_spec("torch") is None:
            continue
        assert importlib.import_module(old) is importlib.import_module(new), old


@pytest.mark.parametrize("old", ["ddpg_jax.train", "ddpg_jax.realtime", "ddpg_jax.diagnostics"])
def test_an_old_path_keeps_its_names(old):
    """``from ddpg_jax.<old> import name`` and monkeypatching an old path's attribute act on the module itself."""
    module = importlib.import_module(old)
    new = importlib.import_module(_compat.MOVED[old])
    assert module.__spec__.name == new.__name__ == _compat.MOVED[old]
    names = {"ddpg_jax.train": ("train", "final_evaluation", "Trainer"), "ddpg_jax.realtime": ("run", "load_actor", "RealtimeArm")}
    for attr in names.get(old, ("analyze_episode", "DiagnosticsConfig")):
        assert getattr(module, attr) is getattr(new, attr)
