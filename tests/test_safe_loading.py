"""Loading a run executes nothing from it, uses the recorded env config, and refuses what the
package cannot reproduce (issue 10, items 7 and 8). Conversion of old runs, atomic writes."""

import base64
import io
import json
import os
import pickle
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from policy_files import random_step_observations

from cotransport_env import ENV_ID, TransportConfig, agent_observations
from cotransport_env.config import V0_OVERRIDES
from training import compare, runs
from training.policies import compose, load_run
from training.trainers.sb3.checks import LABELS
from training.trainers.sb3.export import export_policy


def _labels(mode: str) -> dict:
    """The row label and group name train_ppo records for ``mode``."""
    return {"label": LABELS[mode], "group_name": mode, "seeds_used": []}


REPO = Path(__file__).resolve().parents[1]
GAINS = {"velocity_gain": 4.0, "position_gain": 10.0}


# ----------------------------------------------------------------------------- helpers
def _sb3_run(
    mode, config=None, observe_others=False, net_arch=(16, 16), steps=30, seed=0, log_std=-0.5
):
    """A fresh PPO model and a VecNormalize with non-trivial statistics, for ``mode``. The
    action head is scaled up and shifted so that SB3's clipping matters."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportMultiAgentSB3VecEnv, CoTransportSB3VecEnv

    config = config or TransportConfig()
    if mode == "multi":
        venv = CoTransportMultiAgentSB3VecEnv(
            num_copies=2, config=config, observe_others=observe_others
        )
    else:
        venv = CoTransportSB3VecEnv(num_envs=2, config=config)
    vn = VecNormalize(venv)
    vn.seed(seed)
    vn.reset()
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        vn.step(rng.uniform(-1, 1, (vn.num_envs, *vn.action_space.shape)).astype(np.float32))
    model = PPO("MlpPolicy", vn, seed=seed, device="cpu",
                policy_kwargs={"net_arch": list(net_arch), "log_std_init": log_std})  # fmt: skip
    with torch.no_grad():
        model.policy.action_net.weight.mul_(100.0)
        model.policy.action_net.bias.copy_(torch.linspace(-0.5, 0.5, vn.action_space.shape[0]))
    return model, vn


def _write_run(folder, mode, model, vn, config=None, observe_others=False, **record_kw):
    config = config or TransportConfig()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for tag in runs.TAGS:
        export_policy(model, vn, folder, tag)
    kw = {"gains": GAINS, "residual_scale": 0.3} if mode == "residual" else {}
    runs.write_record(
        folder,
        runs.make_record(mode=mode, config=config, observe_others=observe_others, **kw,
                         **{**_labels(mode), **record_kw}),
    )  # fmt: skip
    return folder


def _copy_run(folder, dest, keep=lambda name: True):
    dest.mkdir()
    for p in folder.iterdir():
        if keep(p.name):
            (dest / p.name).write_bytes(p.read_bytes())
    return dest


def _edit_record(folder, **changes):
    path = Path(folder) / "args.json"
    record = json.loads(path.read_text())
    for key, value in changes.items():
        if value is KeyError:
            record.pop(key)
        else:
            record[key] = value
    path.write_text(json.dumps(record))


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    model, vn = _sb3_run("single")
    return _write_run(tmp_path_factory.mktemp("runs") / "single", "single", model, vn), model, vn


# ----------------------------------------------------------------------------- the forward pass
@pytest.mark.parametrize(
    "mode, observe_others", [("single", False), ("multi", False), ("multi", True)]
)
def test_numpy_policy_matches_sb3_predict(tmp_path, mode, observe_others):
    config = TransportConfig()
    model, vn = _sb3_run(mode, config, observe_others, net_arch=(64, 64))
    policy = load_run(_write_run(tmp_path / "run", mode, model, vn, config, observe_others))
    obs = random_step_observations(config)
    act, state = policy.predict(obs)
    assert state is None and act.dtype == np.float32 and act.shape == (64, 6)
    if mode == "multi":
        per_agent = agent_observations(obs, config, observe_others=observe_others)
        flat = per_agent.reshape(-1, per_agent.shape[-1])
        ref = model.predict(vn.normalize_obs(flat), deterministic=True)[0].reshape(64, 6)
    else:
        ref = model.predict(vn.normalize_obs(obs), deterministic=True)[0]
    np.testing.assert_allclose(act, ref, rtol=0, atol=1e-5)
    assert np.any(np.abs(ref) == 1.0) and np.any(np.abs(ref) < 0.9)  # clipping was exercised
    one, _ = policy.predict(obs[3])
    np.testing.assert_allclose(one, ref[3], rtol=0, atol=1e-5)


def test_residual_policy_is_the_baseline_plus_the_sb3_residual(tmp_path):
    from baselines.qp_controller import QPController

    config = TransportConfig(control_dt=0.1)
    model, vn = _sb3_run("residual", config)
    policy = load_run(_write_run(tmp_path / "run", "residual", model, vn, config))
    obs = random_step_observations(config)
    base, _ = QPController(config, **GAINS).predict(obs)
    residual = model.predict(vn.normalize_obs(obs), deterministic=True)[0]
    np.testing.assert_allclose(policy.predict(obs)[0], compose(base, residual, 0.3), atol=1e-5)


def test_stochastic_actions_are_seeded_gaussian_samples(tmp_path):
    model, vn = _sb3_run("single", log_std=-3.0)
    folder = _write_run(tmp_path / "run", "single", model, vn)
    obs = np.repeat(random_step_observations(TransportConfig(), n=1), 4000, axis=0)
    a = load_run(folder, seed=7)
    b = load_run(folder, seed=7)
    x, y = a.predict(obs, deterministic=False)[0], b.predict(obs, deterministic=False)[0]
    np.testing.assert_array_equal(x, y)
    assert not np.array_equal(x, a.predict(obs, deterministic=False)[0])  # the stream moves on
    assert np.all(np.abs(x) <= 1.0)
    mean = a.actor.mean(a.normalize(obs[:1]))[0]
    std = np.exp(a.actor.log_std)
    inside = np.abs(mean) < 1.0 - 3 * std  # components whose samples are rarely clipped
    assert inside.any()
    z = (x[:, inside] - mean[inside]) / std[inside]
    assert np.all(np.abs(z.mean(axis=0)) < 0.1) and np.all(np.abs(z.std(axis=0) - 1) < 0.1)
    a.seed(7)
    np.testing.assert_array_equal(a.predict(obs, deterministic=False)[0], x)


# ----------------------------------------------------------------------------- nothing runs
class _Payload:
    """Unpickling this calls ``open(marker, "w")``: a file appears if anything unpickles it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _plant_payloads(folder: Path, marker: Path, model) -> list[Path]:
    """Every code file a run folder may hold, each carrying a payload."""
    blob = pickle.dumps(_Payload(marker))
    planted = []
    for name in ("vecnormalize.pkl", "vecnormalize_best.pkl"):
        (folder / name).write_bytes(blob)
        planted.append(folder / name)
    # A real SB3 zip whose data carries a cloudpickled payload, as PPO.load reads it.
    buf = io.BytesIO()
    model.save(buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as src:
        entries = {n: src.read(n) for n in src.namelist()}
    data = json.loads(entries["data"])
    data["lr_schedule"] = {":type:": "x", ":serialized:": base64.b64encode(blob).decode()}
    entries["data"] = json.dumps(data).encode()
    (folder / "checkpoints").mkdir(exist_ok=True)
    for path in (
        folder / "best_model.zip",
        folder / "final_model.zip",
        folder / "checkpoints" / "rl_model_64_steps.zip",
    ):
        with zipfile.ZipFile(path, "w") as dst:
            for n, content in entries.items():
                dst.writestr(n, content)
        planted.append(path)
    return planted


def test_loading_compare_and_render_execute_nothing_from_a_run_folder(tmp_path):
    from stable_baselines3 import PPO

    from training.compare import main as compare
    from training.render import main as render

    model, vn = _sb3_run("single")
    folder = _write_run(tmp_path / "run", "single", model, vn)
    marker = tmp_path / "PAYLOAD_RAN"
    planted = _plant_payloads(folder, marker, model)

    for best in (True, False):
        load_run(folder, best=best).predict(random_step_observations(TransportConfig(), n=2))
    compare(["--runs", str(folder), "--episodes", "1", "--no-plots", "--out", str(tmp_path / "c")])
    render(["--policy", str(folder), "--out", str(tmp_path / "r.gif"), "--steps", "2"])
    for path in planted:  # a code file given directly is refused, not loaded
        if path.suffix == ".zip":
            with pytest.raises(ValueError, match="is code"):
                render(["--policy", str(path), "--out", str(tmp_path / "r.gif"), "--steps", "1"])
    assert not marker.exists()

    # The payloads are live: the loaders that must not be used would have run them.
    with open(planted[0], "rb") as f:
        pickle.load(f)
    assert marker.exists()
    marker.unlink()
    try:
        PPO.load(planted[2], device="cpu")
    except Exception:
        pass  # it may fail after the payload ran
    assert marker.exists()


def test_a_pickle_inside_an_npz_is_refused_not_run(tmp_path, single_run):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    marker = tmp_path / "PAYLOAD_RAN"
    with np.load(run / "policy_best.npz") as f:
        arrays = {k: f[k] for k in f.files}
    arrays["log_std"] = np.array([_Payload(marker)], dtype=object)
    np.savez(run / "policy_best.npz", **arrays)
    with pytest.raises(ValueError, match=r"policy_best\.npz.*plain \.npz"):
        load_run(run)
    np.savez(run / "normalization_final.npz", norm_obs=np.array([_Payload(marker)], object))
    with pytest.raises(ValueError, match=r"normalization_final\.npz"):
        load_run(run, best=False)
    assert not marker.exists()


def _add_npy_member(path: Path, name: str, header: dict, data: bytes = b"") -> None:
    """Append a member to an .npz whose .npy header declares ``header`` (shape, dtype) and
    holds only ``data``: what a file would claim, whatever it really contains."""
    import io
    import zipfile

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"fortran_order": False, **header})
    with zipfile.ZipFile(path, "a") as z:
        z.writestr(f"{name}.npy", buf.getvalue() + data)


def test_an_npz_is_checked_from_its_headers_before_any_data_is_read(tmp_path, single_run):
    """A 4 GiB array declared in a few bytes is refused from its header (nothing is allocated:
    a file of a few MB used to take 4 GB and 24 s); so is a member of an unknown name."""
    import tracemalloc

    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    _add_npy_member(run / "policy_best.npz", "action_bias_extra", {"shape": (8,), "descr": "<f4"})
    with pytest.raises(ValueError, match=r"unexpected member 'action_bias_extra\.npy'"):
        load_run(run)
    run = _copy_run(folder, tmp_path / "big")
    _add_npy_member(run / "policy_best.npz", "hidden_9_weight", {"shape": (2**30,), "descr": "<f4"})
    tracemalloc.start()
    with pytest.raises(
        ValueError, match=r"hidden_9_weight: declares \(1073741824,\) float32 \(4096 MiB\)"
    ):
        load_run(run)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 64 * 2**20, peak
    run = _copy_run(folder, tmp_path / "dtype")
    _add_npy_member(
        run / "normalization_best.npz", "gamma", {"shape": (), "descr": "|V8"}, b"\0" * 8
    )
    with pytest.raises(ValueError, match=r"normalization_best\.npz.*gamma: dtype \|V8"):
        load_run(run)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"clip_obs": 1e300}, r"clip_obs must lie in \[0.001, 10000\]"),
        ({"epsilon": 1e-300}, r"epsilon must lie in \[1e-12, 1\]"),
        ({"clip_obs": 0.0}, "clip_obs must lie in"),
    ],
)
def test_statistics_that_would_overflow_the_actor_are_refused_at_load(
    tmp_path, single_run, change, message
):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    with np.load(run / "normalization_best.npz") as f:
        arrays = {k: f[k] for k in f.files}
    arrays["obs_var"] = np.zeros_like(arrays["obs_var"])
    arrays.update({k: np.array(v) for k, v in change.items()})
    np.savez(run / "normalization_best.npz", **arrays)
    with pytest.raises(ValueError, match=message):
        load_run(run)


def test_weights_whose_actions_overflow_are_refused_before_any_episode(tmp_path, single_run):
    """Finite weights can still give inf or NaN actions: load_run plays the policy on
    observations over its space (the bounds and inside) and refuses it, naming the file."""
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    with np.load(run / "policy_best.npz") as f:
        arrays = {k: f[k] for k in f.files}
    w = arrays["hidden_0_weight"]  # finite, but sums of +-3e38 overflow to inf - inf = NaN
    arrays["hidden_0_weight"] = np.where(np.indices(w.shape).sum(axis=0) % 2, 3e38, -3e38).astype(
        w.dtype
    )
    np.savez(run / "policy_best.npz", **arrays)
    with pytest.raises(ValueError, match=r"policy_best\.npz: the policy's actions are not finite"):
        load_run(run)


def _load_without_torch(models, rel):
    """Load every run ``models/<rel>`` in a fresh interpreter where torch, SB3 and cloudpickle
    cannot be imported, and act once with each; prints ``<folder's mode> <mode> ok`` a run."""
    code = f"""
import sys, warnings
for name in ("torch", "stable_baselines3", "cloudpickle"):
    sys.modules[name] = None  # importing any of them now raises ImportError
import numpy as np
import cotransport_env
from training.policies import load_run
from training.runs import read_record
for name in {rel!r}:
    run = {str(models)!r} + "/" + name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy = load_run(run, allow_env_id=read_record(run)["env_id"])
    # The env of the run's observation options (what it observes), the default task else.
    env = cotransport_env.CoTransportEnv(**policy.config.observation_options())
    obs, _ = env.reset(seed=0)
    act, _ = policy.predict(obs)
    assert act.shape == (6,) and np.all(np.abs(act) <= 1), act
    print(name.split("/")[-2], policy.mode, "ok")
"""
    return subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=False
    )


def _data_only_and_loaded(models, runs):
    """Check each run folder holds the data files and no zip or pickle, then load them all
    without torch (:func:`_load_without_torch`); returns the runs' paths under ``models`` and
    the loader's completed process (exit status 0 checked)."""
    for run in runs:
        names = {p.name for p in run.iterdir()}
        assert {"args.json", "policy_best.npz", "normalization_best.npz"} <= names
        assert not [n for n in names if n.endswith((".zip", ".pkl"))], (run, names)
    rel = [r.relative_to(models).as_posix() for r in runs]
    out = _load_without_torch(models, rel)
    assert out.returncode == 0, out.stderr
    return rel, out


def test_shipped_runs_are_data_and_load_without_torch_or_sb3():
    models = REPO / "training" / "models"
    runs = sorted(p.parent for p in models.glob("*/*/seed*/args.json"))
    # Every shipped group (<preset>/<mode>) of train_ppo with its seeds, and nothing else;
    # runs of other trainers (record key "trainer": RLlib, BenchMARL) are shipped beside them.
    study = [
        r for r in runs if json.loads((r / "args.json").read_text()).get("trainer", "sb3") == "sb3"
    ]
    # The study's groups (training.evaluation.study.jobs.MODE_PRESETS); compare's default
    # table (SHIPPED_RUNS) among them, each with its 5 seeds.
    from training.evaluation.study.jobs import MODE_PRESETS

    groups = {r.parent.relative_to(models).as_posix() for r in study}
    designed = {f"{p}/{m}" for m, presets in MODE_PRESETS.items() for p in presets}
    assert set(compare.SHIPPED_RUNS) <= groups <= designed, sorted(groups - designed)
    for group in compare.SHIPPED_RUNS:
        assert len([r for r in study if r.parent.relative_to(models).as_posix() == group]) >= 5
    rel, out = _data_only_and_loaded(models, runs)
    # train_ppo's runs sit in a folder named after their mode; the others' mode is recorded
    modes = [json.loads((models / r / "args.json").read_text())["mode"] for r in rel]
    assert all(r.split("/")[1] == m for r, m in zip(rel, modes, strict=True) if models / r in study)
    assert out.stdout.split() == [w for r, m in zip(rel, modes, strict=True)
                                  for w in (r.split("/")[1], m, "ok")]  # fmt: skip


def test_the_shipped_ablation_runs_are_data_and_load_without_torch_or_sb3():
    """The study's ablation runs (training/models/ablation, checked in so a fresh clone keeps
    them): exactly the runs its default ablation trains, data files only, each loading and
    acting without torch, SB3 or cloudpickle importable."""
    from training import MODELS_DIR
    from training.evaluation.study import ABLATION_MODES, TRAIN_SCENARIOS, build_parser
    from training.evaluation.study.jobs import Layout, ablation_jobs

    seeds = build_parser().parse_args([]).ablation_seeds
    trains, _ = ablation_jobs(Layout.of(None), seeds, ABLATION_MODES, TRAIN_SCENARIOS, 1, 1.0,
                              True, None)  # fmt: skip
    models = MODELS_DIR / "ablation"
    runs = sorted(p.parent for p in models.glob("*/*/seed*/args.json"))
    assert runs == sorted(job.output for job in trains) and len(runs) >= 8
    rel, out = _data_only_and_loaded(models, runs)
    assert out.stdout.split() == [w for r in rel for w in (r.split("/")[1],) * 2 + ("ok",)]


def test_best_false_without_a_final_policy_names_the_missing_file(single_run, tmp_path):
    # What the shipped runs are when they keep only their best model.
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run", keep=lambda name: "final" not in name)
    load_run(run)
    with pytest.raises(ValueError, match=r"policy_final\.npz is missing"):
        load_run(run, best=False)


# ----------------------------------------------------------------------------- the record
def test_load_run_uses_the_recorded_config_not_todays_defaults(tmp_path):
    config = TransportConfig(n_robots=4, dim=3, control_dt=0.1, command="lissajous",
                             max_separation=4.0, termination_penalty=0.5)  # fmt: skip
    model, vn = _sb3_run("residual", config)
    folder = _write_run(tmp_path / "run", "residual", model, vn, config)
    policy = load_run(folder)
    assert policy.config == config != TransportConfig()
    assert policy.config.to_record() == config.to_record()
    assert policy.base.config == config
    act, _ = policy.predict(random_step_observations(config, n=3))
    assert act.shape == (3, 12)
    # The rendering script plays a run on its recorded config.
    from training.render import main as render

    summary = render(["--policy", str(folder), "--out", str(tmp_path / "r.gif"), "--steps", "3"])
    assert summary["steps"] == 3


def test_record_round_trip_and_layout(tmp_path):
    config = TransportConfig(control_dt=0.02)
    record = runs.make_record(
        mode="multi",
        config=config,
        args={"out": tmp_path, "seed": 3},
        hyperparameters={"n_envs": 4},
        observe_others=True,
        gains=GAINS,  # dropped outside residual mode
        **_labels("multi"),
    )
    runs.write_record(tmp_path, record)
    back = runs.read_record(tmp_path)
    assert back == json.loads(json.dumps(record))
    assert back["format_version"] == runs.FORMAT_VERSION and back["env_id"] == ENV_ID
    assert back["env_config"] == config.to_record() and back["args"]["out"] == str(tmp_path)
    assert (back["obs_size"], back["action_size"], back["gains"]) == (16, 2, None)
    with pytest.raises(ValueError, match="gains and residual_scale"):
        runs.make_record(mode="residual", config=config, **_labels("residual"))
    with pytest.raises(ValueError, match="mode must be one of"):
        runs.make_record(mode="ppo", config=config, **_labels("single"))
    bad = dict(record, obs_size=0)
    with pytest.raises(ValueError, match="obs_size"):
        runs.write_record(tmp_path / "x", bad)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"format_version": KeyError}, r"old format.*training\.convert_run"),
        ({"format_version": 2}, "format_version 2"),
        ({"mode": KeyError}, r"lacks \['mode'\]"),
        ({"mode": "dqn"}, "mode must be one of"),
        ({"env_id": "CoTransport-v9"}, "trained on CoTransport-v9"),
        ({"obs_size": 16}, r"observation/action sizes \(16, 6\)"),
        ({"action_size": 2}, r"observation/action sizes \(14, 2\)"),
    ],
)
def test_bad_records_are_refused_naming_args_json(single_run, tmp_path, change, message):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    _edit_record(run, **change)
    with pytest.raises(ValueError, match=message) as info:
        load_run(run)
    assert "args.json" in str(info.value)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c.update(friction=0.3), r"unknown fields \['friction'\]"),
        (lambda c: c.pop("contact_gain"), r"missing fields \['contact_gain'\]"),
        (lambda c: c.update(command={"name": "spiral"}), "unknown command 'spiral'"),
        (lambda c: c.update(dim=4), "dim must be"),
    ],
)
def test_configs_this_package_cannot_rebuild_are_refused(single_run, tmp_path, edit, message):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    record = json.loads((run / "args.json").read_text())
    edit(record["env_config"])
    (run / "args.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match=message) as info:
        load_run(run)
    assert "args.json: env_config cannot be rebuilt" in str(info.value)


def test_weights_for_another_observation_size_are_refused_not_broadcast(tmp_path):
    # Today's broadcast error: weights and statistics for one agent layout, a record for
    # another (here: trained with observe_others, recorded without).
    config = TransportConfig()
    model, vn = _sb3_run("multi", config, observe_others=True)
    folder = _write_run(tmp_path / "run", "multi", model, vn, config, observe_others=False)
    with pytest.raises(ValueError, match=r"policy_best\.npz: the network maps 16 inputs"):
        load_run(folder)
    # Statistics of another size than the weights: the normalisation file is named.
    other, vn12 = _sb3_run("multi", config, observe_others=False)
    folder2 = _write_run(tmp_path / "run2", "multi", other, vn12, config)
    runs.atomic_write_npz(
        folder2 / "normalization_best.npz",
        **dict(np.load(folder / "normalization_best.npz", allow_pickle=False)),
    )
    with pytest.raises(ValueError, match=r"normalization_best\.npz: statistics for 16"):
        load_run(folder2)
    # A run for other robots than the env it is played on: a clear error, not numpy's.
    policy = load_run(folder2, best=False)
    with pytest.raises(ValueError, match=r"observation must have shape \(14,\)"):
        policy.predict(np.zeros((3, 19)))


def test_an_older_env_id_loads_only_when_allowed_and_then_warns(single_run, tmp_path):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    _edit_record(run, env_id="CoTransport-v0")
    with pytest.raises(ValueError, match=r"trained on CoTransport-v0, this package is"):
        load_run(run)
    with pytest.warns(UserWarning, match="CoTransport-v0"):
        policy = load_run(run, allow_env_id="CoTransport-v0")
    assert policy.env_id == "CoTransport-v0"
    with pytest.raises(ValueError, match="trained on CoTransport-v0"):
        load_run(run, allow_env_id=["CoTransport-v7"])


@pytest.mark.parametrize("target", ["args.json", "policy_best.npz", "normalization_best.npz"])
@pytest.mark.parametrize("damage", ["missing", "garbage", "truncated"])
def test_missing_or_corrupted_files_are_named(single_run, tmp_path, target, damage):
    folder, _, _ = single_run
    run = _copy_run(folder, tmp_path / "run")
    path = run / target
    if damage == "missing":
        path.unlink()
    elif damage == "garbage":
        path.write_bytes(b"\x00\xffnot what it should be")
    else:
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match=target.replace(".", r"\.")):
        load_run(run)


def test_a_folder_that_is_not_a_run_is_named(tmp_path):
    with pytest.raises(ValueError, match="not a training run folder"):
        load_run(tmp_path)
    with pytest.raises(ValueError, match="no such folder"):
        load_run(tmp_path / "nope")


# ----------------------------------------------------------------------------- export
def test_export_refuses_what_the_loader_cannot_run(tmp_path):
    import torch
    from stable_baselines3 import PPO

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    venv = CoTransportSB3VecEnv(num_envs=2)
    relu = PPO("MlpPolicy", venv, device="cpu",
               policy_kwargs={"net_arch": [8], "activation_fn": torch.nn.ReLU})  # fmt: skip
    with pytest.raises(ValueError, match="unsupported layer ReLU"):
        export_policy(relu, None, tmp_path, "best")
    sde = PPO("MlpPolicy", venv, device="cpu", use_sde=True, policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match="gSDE"):
        export_policy(sde, None, tmp_path, "best")
    with pytest.raises(ValueError, match="tag must be one of"):
        export_policy(relu, None, tmp_path, "last")
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_dict_net_arch_and_no_normalization_export_and_load(tmp_path):
    from stable_baselines3 import PPO

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    venv = CoTransportSB3VecEnv(num_envs=2)
    for k, arch in enumerate(({"pi": [32, 8], "vf": [4]}, {"pi": [], "vf": [4]})):
        model = PPO("MlpPolicy", venv, device="cpu", seed=k, policy_kwargs={"net_arch": arch})
        folder = tmp_path / f"run{k}"
        folder.mkdir()
        export_policy(model, None, folder, "best")
        runs.write_record(
            folder, runs.make_record(mode="single", config=TransportConfig(), **_labels("single"))
        )
        policy = load_run(folder)
        obs = random_step_observations(TransportConfig(), n=8)
        ref = model.predict(obs.astype(np.float32), deterministic=True)[0]
        np.testing.assert_allclose(policy.predict(obs)[0], ref, atol=1e-5)
        assert policy.actor.architecture["net_arch_pi"] == arch["pi"]


# ----------------------------------------------------------------------------- conversion
def _old_format_run(folder: Path, mode="single", config=None, with_final=True):
    """A run folder as train_ppo wrote it before format 1: zips, pickles, repr strings."""
    config = config or TransportConfig(control_dt=0.05, **V0_OVERRIDES)
    model, vn = _sb3_run(mode, config)
    folder.mkdir(parents=True)
    model.save(folder / "best_model.zip")
    with open(folder / "vecnormalize_best.pkl", "wb") as f:
        pickle.dump(vn, f)
    if with_final:
        model.save(folder / "final_model.zip")
        with open(folder / "vecnormalize.pkl", "wb") as f:
            pickle.dump(vn, f)
    old_fields = {k: v for k, v in config.to_kwargs().items() if k not in V0_OVERRIDES}
    record = {
        "args": {"mode": mode, "seed": 0, "control_dt": config.control_dt, "env_kwargs": "{}",
                 "observe_others": False},
        "hyperparameters": {"net_arch": [16, 16], "residual_scale": 0.3},
        "env_config": {k: repr(v) for k, v in old_fields.items()},
        "gains": GAINS if mode == "residual" else None,
    }  # fmt: skip
    (folder / "args.json").write_text(json.dumps(record, indent=2))
    (folder / "train_summary.json").write_text('{"env_steps": 64}')
    return model, vn


@pytest.mark.parametrize("mode", ["single", "residual"])
def test_convert_run_writes_data_files_equal_to_the_sb3_model(tmp_path, mode):
    from training.convert_run import main as convert

    old = tmp_path / "old"
    config = TransportConfig(control_dt=0.05, command="paper", start="paper", **V0_OVERRIDES)
    model, vn = _old_format_run(old, mode, config)
    out = convert([str(old), "--out", str(tmp_path / "new")])
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["args.json", "train_summary.json", "policy_best.npz",
                            "policy_final.npz", "normalization_best.npz",
                            "normalization_final.npz"])  # fmt: skip
    record = runs.read_record(out)
    assert record["env_id"] == runs.OLD_FORMAT_ENV_ID == "CoTransport-v0"
    assert record["env_config"] == config.to_record()
    assert record["conversion"]["original_record"] == json.loads((old / "args.json").read_text())
    assert record["conversion"]["fields_absent_from_the_old_record"] == sorted(V0_OVERRIDES)
    with pytest.warns(UserWarning):
        policy = load_run(out, allow_env_id="CoTransport-v0")
    assert policy.config == config
    obs = random_step_observations(TransportConfig(), n=16)
    ref = model.predict(vn.normalize_obs(obs), deterministic=True)[0]
    if mode == "residual":
        from baselines.qp_controller import QPController

        ref = compose(QPController(config, **GAINS).predict(obs)[0], ref, 0.3)
    np.testing.assert_allclose(policy.predict(obs)[0], ref, atol=1e-5)
    # In place: the safe files join the old ones; a second conversion has nothing to do.
    convert([str(old)])
    assert (old / "policy_best.npz").is_file() and (old / "best_model.zip").is_file()
    with pytest.raises(SystemExit) as exc:
        convert([str(old)])
    assert exc.value.code == 2


def test_convert_run_refuses_a_config_it_cannot_rebuild_exactly(tmp_path, capsys):
    from training.convert_run import main as convert

    old = tmp_path / "old"
    _old_format_run(old, with_final=False)
    record = json.loads((old / "args.json").read_text())
    good = dict(record["env_config"])
    cases = [
        ({"command": f"__import__('os').system('touch {tmp_path}/PWNED')"},
         "not a built-in command family"),
        ({"friction": "0.1"}, r"fields this version does not know: \['friction'\]"),
        ({"contact_gain": "30"}, r"contact_gain: '30' -> '30.0'"),  # the repr must come back
        ({"max_separation": "-1.0"}, "max_separation must be"),
    ]  # fmt: skip
    for change, message in cases:
        record["env_config"] = {**good, **change}
        (old / "args.json").write_text(json.dumps(record))
        with pytest.raises(SystemExit) as exc:
            convert([str(old), "--out", str(tmp_path / "new")])
        assert exc.value.code == 2, message
        assert re.search(message, capsys.readouterr().err), message
    assert not (tmp_path / "new").exists() and not (tmp_path / "PWNED").exists()


# ----------------------------------------------------------------------------- atomic writes
def test_atomic_writes_replace_whole_files_or_nothing(tmp_path):
    path = tmp_path / "a.json"
    runs.atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError, match="interrupted"), runs.atomic_writer(path, "w") as f:
        f.write("half of the new")
        raise RuntimeError("interrupted")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary left
    runs.atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"new"
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as open(path, "w") would give
    runs.atomic_write_json(path, {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]}
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        runs.atomic_write_json(path, {"x": float("nan")})
    with pytest.raises(ValueError, match="object array"):
        runs.atomic_write_npz(tmp_path / "b.npz", x=np.array([object()]))
    assert json.loads(path.read_text()) == {"x": [1, 2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
