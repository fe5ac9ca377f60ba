"""The layout's rules, read from the source (every import statement, those inside functions
included): the layers import downwards only, training/'s rooms have no cycle, no module takes
another's private name, the run-folder package imports no training library, and no library
module imports a command-line script by its old path."""

import ast
import json
import os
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


def _toy_run(folder: Path, label: str, group: str, seed: int) -> None:
    """What a new trainer's adapter does: its own arrays of an MlpActor, written through
    training.runs with its record (its label and group name, its trainer name)."""
    import numpy as np

    from cotransport_env import TransportConfig
    from training import runs

    config = TransportConfig()
    obs_size, action_size = runs.expected_sizes(config, "single")
    rng = np.random.default_rng(seed)
    arch = {"format_version": runs.FORMAT_VERSION, "policy": "MlpPolicy", "net_arch_pi": [8],
            "activation": "tanh", "obs_size": obs_size, "action_size": action_size,
            "distribution": "diag_gaussian", "output": "clip"}  # fmt: skip
    actor = {
        "hidden_0_weight": rng.normal(0, 0.1, (8, obs_size)).astype(np.float32),
        "hidden_0_bias": np.zeros(8, np.float32),
        "action_weight": rng.normal(0, 0.1, (action_size, 8)).astype(np.float32),
        "action_bias": np.zeros(action_size, np.float32),
        "log_std": np.zeros(action_size, np.float32),
        "action_low": -np.ones(action_size, np.float32),
        "action_high": np.ones(action_size, np.float32),
        "architecture": np.array(json.dumps(arch)),
    }
    folder.mkdir(parents=True)
    arrays, norm = runs.stamped_export(actor, None, 123, "toy export")
    runs.write_export(folder, "best", arrays, norm)
    record = runs.make_record(mode="single", config=config, args={"seed": seed}, label=label,
                              group_name=group, seeds_used=[[seed, seed + 1]], trainer="toy",
                              algorithm="hill climbing")  # fmt: skip
    runs.write_record(folder, record)


def test_a_new_trainer_is_its_adapter_alone_compare_shows_its_runs_by_their_record(tmp_path):
    """No module of evaluation/ or runs/ names the toy trainer, yet its seed group loads and is
    a row labelled as its record says (the folder name is its group name, so not repeated)."""
    from cotransport_env import TransportConfig
    from training.evaluation import compare

    group = tmp_path / "toy_hc"
    for seed in (0, 1):
        _toy_run(group / f"seed{seed}", "Toy hill climbing", "toy_hc", seed)
    rows = compare.build_policies(TransportConfig(), [group], 0.05, include_random=False)
    assert "Toy hill climbing" in rows and len(rows["Toy hill climbing"]) == 2
    other = tmp_path / "elsewhere"
    _toy_run(other / "seed0", "Toy hill climbing", "toy_hc", 0)
    rows = compare.build_policies(TransportConfig(), [other], 0.05, include_random=False)
    assert "Toy hill climbing (elsewhere)" in rows


@pytest.mark.parametrize("bad", ["two\nlines", "", 7])
def test_a_row_label_is_one_printable_line(tmp_path, bad):
    with pytest.raises(ValueError, match="label must be a non-empty one-line string"):
        _toy_run(tmp_path / "run", bad, "toy", 0)


def test_an_old_record_gets_the_label_its_trainer_gave_and_a_newline_is_refused():
    from training import runs

    assert runs.row_label({"mode": "residual"}) == "PPO residual"
    assert runs.group_name({"mode": "mappo"}) == "mappo"
    rllib = {"trainer": "rllib", "algorithm": "ppo", "mode": "multi"}
    assert (runs.row_label(rllib), runs.group_name(rllib)) == ("RLlib PPO multi", "rllib_multi")
    marl = {"trainer": "benchmarl", "algorithm": "mappo", "mode": "multi"}
    assert (runs.row_label(marl), runs.group_name(marl)) == ("BenchMARL MAPPO", "benchmarl_mappo")
    with pytest.raises(ValueError, match="one-line"):
        runs.row_label(
            {"trainer": "benchmarl", "algorithm": "mappo\n| injected |", "mode": "multi"}
        )
    with pytest.raises(ValueError, match="carries no row label"):
        runs.row_label({"trainer": "toy", "mode": "single"})


def test_the_run_records_legacy_evaluation_seed_is_the_trainers():
    from training.evaluation import EVAL_ENV_SEED
    from training.runs import record

    assert record._LEGACY_EVAL_SEED == EVAL_ENV_SEED


@pytest.mark.parametrize(
    "name", ["train_ppo", "train_rllib", "train_benchmarl", "compare", "study", "gain_search"]
)
def test_python_dash_m_of_an_old_script_path_runs_the_script(name):
    """``python -m training.<old name> --help`` is the new module's own command line (the
    README's and the Makefile's commands), without a warning."""
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-m", f"training.{name}", "--help"], capture_output=True,
                         text=True, env=env, cwd=REPO, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage:") and not out.stderr, out.stderr
