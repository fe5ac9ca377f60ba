"""The installed wheel is the same program (issue 10, item 9): configs and shipped runs are
package data, and every console script works from the wheel outside the repository."""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The source folders copied to build the wheel (benchmarks/ too: the wheel must leave it out).
PACKAGES = ("cotransport_env", "baselines", "training", "benchmarks")
#: What the wheel installs at the top of site-packages: the three packages, nothing generic.
TOP_LEVEL = {"cotransport_env", "baselines", "training"}
SCRIPTS = {
    "cotransport-reproduce": "baselines.reproduce_paper:cli",
    "cotransport-train": "training.trainers.sb3.train:cli",
    "cotransport-compare": "training.evaluation.compare:cli",
    "cotransport-study": "training.evaluation.study:cli",
    "cotransport-train-rllib": "training.trainers.rllib:cli",
    "cotransport-train-benchmarl": "training.trainers.benchmarl:cli",
}
RUN_FILES = ("args.json", "policy_best.npz", "normalization_best.npz", "train_summary.json",
             "eval_log.csv", "evaluations.npz")  # fmt: skip


def _data_files() -> list[str]:
    """What must ship: every config, and every data file of the shipped runs (each run of
    the default table, the seeds of a group included, and the study's ablation runs)."""
    from training import compare

    files = [f"training/configs/{p.name}" for p in (REPO / "training/configs").glob("*.json")]
    files.append("training/models/README.md")
    files.append("cotransport_env/benchmarl/conf/transport.yaml")
    files.append("cotransport_env/kernel_template.py.in")  # kernel_rules renders from it
    groups = [*compare.shipped_runs(), *(REPO / "training/models/nominal").glob("rllib_*")]
    groups += (REPO / "training/models/nominal").glob("benchmarl_*")
    runs = [r for g in groups for r in (compare.seed_folders(g) or [g])]
    assert len(runs) >= len(compare.SHIPPED_RUNS)
    ablation = sorted(
        p.parent for p in (REPO / "training/models/ablation").glob("*/*/seed*/args.json")
    )
    assert ablation  # the study's ablation runs, which it reads (tests/test_safe_loading.py)
    runs += ablation
    for run in runs:
        for name in RUN_FILES:
            files.append((run / name).relative_to(REPO).as_posix())
    return sorted(files)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel built from a copy of the source tree (the checkout stays untouched)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "checkpoints", "tb")
    for name in PACKAGES:
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
         "--no-index", "-q", "-w", str(tmp / "dist")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    (path,) = (tmp / "dist").glob("cotransport_env-*.whl")
    return path


def test_the_wheel_holds_configs_and_shipped_runs_and_no_code_files(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        scripts = z.read(entry_points).decode()
    missing = [f for f in _data_files() if f not in names]
    assert not missing, f"not in the wheel: {missing}"
    assert {"training/runs/__init__.py", "training/convert_run.py", "training/policies.py"} <= names
    # the old module paths (python -m training.train_ppo, ...) ship beside the new rooms
    assert {
        "training/train_ppo.py",
        "training/compare.py",
        "training/trainers/sb3/train.py",
    } <= names
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == TOP_LEVEL, f"top-level names in the wheel: {sorted(top)}"
    assert not [n for n in names if n.endswith((".zip", ".pkl"))]
    assert not [n for n in names if n.startswith(("tests/", "docs/"))]
    for name, target in SCRIPTS.items():
        assert f"{name} = {target}" in scripts


# Runs in a fresh interpreter, from a folder outside the checkout, with only the installed
# wheel on PYTHONPATH (the venv's editable install comes after it on sys.path).
SCRIPT = r"""
import contextlib, importlib.metadata as md, io, json, sys
target, out = sys.argv[1], sys.argv[2]
import baselines, cotransport_env, training
dist = md.distribution("cotransport-env")
where = {m.__name__: m.__file__ for m in (baselines, cotransport_env, training)}
where["dist-info"] = str(dist.locate_file(""))
scripts = {ep.name: ep for ep in dist.entry_points if ep.group == "console_scripts"}
text = {}
for name, argv in (
    ("cotransport-reproduce", ["--quick", "--seconds", "2", "--control-dt", "0.05",
                               "--no-figures", "--out", out + "/paper"]),
    ("cotransport-train", ["--mode", "residual", "--total-timesteps", "64", "--n-envs", "2",
                           "--eval-freq", "64", "--checkpoint-freq", "64",
                           "--no-progress-bar", "--out", out + "/run"]),
    ("cotransport-compare", ["--episodes", "2", "--no-plots", "--out", out + "/compare"]),
):
    fn = scripts[name].load()
    where[name] = sys.modules[fn.__module__].__file__
    sys.argv = [name, *argv]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        fn()
    text[name] = buf.getvalue()
from training.policies import load_run
trained = load_run(out + "/run")
print(json.dumps({"where": where, "text": text, "trained": [trained.mode, trained.env_id]}))
"""


def test_console_scripts_run_from_the_installed_wheel(wheel, tmp_path):
    target = tmp_path / "site"
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target",
         str(target), str(wheel)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONPATH"] = str(target)
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(target), str(tmp_path / "out")],
        cwd=elsewhere, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    for name, path in result["where"].items():
        assert path.startswith(str(target)), (name, path)  # not the checkout
    table = result["text"]["cotransport-compare"]
    rows = [line.split("|")[1].strip() for line in table.splitlines() if line.startswith("| ")]
    assert rows[0] == "policy" and "QP, paper gains (set 1)" in rows
    assert any(r.startswith("QP, tuned gains (k_v=") for r in rows), rows
    from training import compare
    from training.trainers.sb3.checks import LABELS

    for name in compare.SHIPPED_RUNS:  # "<preset>/<mode>": one row each
        preset, mode = name.split("/")
        label = LABELS[mode]
        trained_on = f"trained on scenario={preset}"
        assert any(
            r.startswith(label) and ((trained_on in r) == (preset != "nominal")) for r in rows
        ), (name, rows)
    assert "set 1: steady |v_o - v_c| mean" in result["text"]["cotransport-reproduce"]
    import cotransport_env

    assert result["trained"] == ["residual", cotransport_env.ENV_ID]
    assert not list(elsewhere.iterdir())  # nothing was written into the working folder
