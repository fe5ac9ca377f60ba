"""The layout's rules, read from the source (every import statement, those inside functions
included): the layers import downwards only, training/'s rooms have no cycle, no module takes
another's private name, the run-folder package imports no training library, and no library
module imports a command-line script by its old path."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Lower layers first: a package may import those before it, never those after.
LAYERS = ("cotransport_env", "baselines", "training")
#: The old module paths of training/ (each is the new module under its earlier name).
ALIASES = (
    "train_ppo", "train_checks", "mappo", "residual", "train_rllib", "train_benchmarl",
    "compare", "study", "gain_search", "gains", "statistics", "stop_signals",
)  # fmt: skip
TRAINING_LIBRARIES = ("torch", "stable_baselines3", "sb3_contrib", "ray", "benchmarl", "torchrl")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules(package: str) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((REPO / package).rglob("*.py"))}


def _imports(path: Path) -> list[tuple[str, tuple[str, ...], int]]:
    """``(module, names, line)`` of every import in ``path`` (relative ones resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    me = _module_name(path).split(".")
    package = me if path.name == "__init__.py" else me[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, (), node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            found.append((base, tuple(a.name for a in node.names), node.lineno))
    return found


def _internal_targets(module: str, names: tuple[str, ...], known: dict[str, Path]) -> list[str]:
    """The package modules an import reaches: the module itself, or ``from pkg import mod``'s
    submodules."""
    targets = [module] if module in known else []
    targets += [f"{module}.{n}" for n in names if f"{module}.{n}" in known]
    return targets


ALL = {name: path for layer in LAYERS for name, path in _modules(layer).items()}


def test_the_layers_import_downwards_only():
    wrong = []
    for name, path in ALL.items():
        mine = LAYERS.index(name.split(".")[0])
        for module, _, line in _imports(path):
            top = module.split(".")[0]
            if top in LAYERS and LAYERS.index(top) > mine:
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {module}")
            if top == "benchmarks":
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {module} (not in the wheel)")
    assert not wrong, wrong


def test_no_module_imports_another_modules_private_name():
    wrong = []
    for _name, path in _modules("training").items() | _modules("baselines").items():
        for module, names, line in _imports(path):
            if module.split(".")[0] not in LAYERS:
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {private} from {module}")
    assert not wrong, wrong


def test_the_run_folder_package_imports_no_training_library():
    wrong = []
    for _name, path in _modules("training/runs").items():
        for module, _, line in _imports(path):
            if module.split(".")[0] in TRAINING_LIBRARIES:
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {module}")
            if module.startswith(("training.trainers", "training.evaluation")):
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {module} (a room above)")
    assert not wrong, wrong


def test_no_library_module_imports_a_script_by_its_old_path_and_evaluation_names_no_trainer():
    old = {f"training.{a}" for a in ALIASES}
    wrong = []
    for name, path in _modules("training").items():
        if name in old:
            continue
        for module, names, line in _imports(path):
            reached = {module, *(f"{module}.{n}" for n in names)}
            if reached & old:
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {sorted(reached & old)}")
            if name.startswith("training.evaluation") and module.startswith("training.trainers"):
                wrong.append(f"{path.relative_to(REPO)}:{line} imports {module}")
    assert not wrong, wrong


def test_training_has_no_import_cycle():
    known = {
        n: p for n, p in _modules("training").items() if n not in {f"training.{a}" for a in ALIASES}
    }
    graph = {
        name: {t for m, names, _ in _imports(path) for t in _internal_targets(m, names, known)}
        - {name}
        for name, path in known.items()
    }
    # A package's __init__ re-exporting its own submodules is not a cycle of the rooms.
    for name in graph:
        graph[name] = {t for t in graph[name] if not name.startswith(t + ".")}
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join([*stack[stack.index(nxt) :], nxt]))
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles


@pytest.mark.parametrize("alias", ALIASES)
def test_an_old_module_path_is_the_new_module(alias):
    import importlib

    module = importlib.import_module(f"training.{alias}")
    assert module.__name__.startswith(
        ("training.trainers.", "training.evaluation.", "training.runs.")
    )
    assert module.__file__ != str(REPO / "training" / f"{alias}.py")
