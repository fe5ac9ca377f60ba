"""Mode sac of train_ppo (issue 22): stable-baselines3's SAC, exported as a SquashedGaussianMlp
policy file that load_run plays in numpy, equal to SB3's own deterministic predict; its
hyperparameter checks; bad policy files."""

import json
from pathlib import Path

import numpy as np
import pytest
from policy_files import edit_architecture, random_step_observations

from cotransport_env import TransportConfig
from training import runs
from training.policies import load_run
from training.trainers.sb3.export import export_policy


def _sac_model(seed=0, net_arch=(32, 16), sharpen=True):
    """A fresh SB3 SAC with a VecNormalize holding non-trivial statistics; the mean
    head scaled up so that the tanh saturates on some entries and not on others."""
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportSB3VecEnv
    from training.trainers.sb3.sac import make_sac

    vn = VecNormalize(CoTransportSB3VecEnv(num_envs=2))
    vn.seed(seed)
    vn.reset()
    rng = np.random.default_rng(seed)
    for _ in range(30):
        vn.step(rng.uniform(-1, 1, (2, 6)).astype(np.float32))
    hp = {"learning_rate": 3e-4, "buffer_size": 100, "learning_starts": 10, "batch_size": 8,
          "tau": 0.005, "gamma": 0.98, "train_freq": 1, "gradient_steps": 1,
          "ent_coef": "auto", "net_arch": list(net_arch)}  # fmt: skip
    model = make_sac(vn, hp, seed, 0, None)
    if not sharpen:
        return model, vn
    import torch

    with torch.no_grad():
        model.policy.actor.mu.weight.mul_(30.0)
        model.policy.actor.mu.bias.copy_(torch.linspace(-0.5, 0.5, 6))
        model.policy.actor.log_std.bias.copy_(torch.linspace(-25.0, 5.0, 6))  # both clips
    return model, vn


def _run_folder(folder: Path, model, vn):
    folder.mkdir(parents=True)
    for tag in runs.TAGS:
        export_policy(model, vn, folder, tag)
    record = runs.make_record(mode="single", config=TransportConfig(), label="SAC single",
                              group_name="sac", seeds_used=[], algorithm="sac")  # fmt: skip
    runs.write_record(folder, record)
    return folder


def test_the_numpy_sac_policy_is_sb3s_deterministic_predict(tmp_path):
    model, vn = _sac_model()
    policy = load_run(_run_folder(tmp_path / "run", model, vn))
    assert policy.actor.policy == runs.SQUASHED_GAUSSIAN_POLICY
    obs = random_step_observations(TransportConfig(), n=256)
    act, _ = policy.predict(obs)
    ref = np.asarray(model.predict(vn.normalize_obs(obs), deterministic=True)[0])
    assert act.shape == ref.shape == (256, 6)
    np.testing.assert_allclose(act, ref, rtol=0, atol=1e-5)
    # Saturated and unsaturated actions both occur, and the actions are not all alike.
    assert np.any(np.abs(ref) > 0.999) and np.any(np.abs(ref) < 0.5) and ref.std() > 0.1
    one, _ = policy.predict(obs[7])
    np.testing.assert_allclose(one, ref[7], rtol=0, atol=1e-5)
    # The Gaussian before the tanh: SB3's mean and std (log_std clipped to [-20, 2]).
    import torch

    x = vn.normalize_obs(obs).astype(np.float32)
    loc, scale = policy.actor.loc_scale(policy.normalize(obs))
    with torch.no_grad():
        mu, log_std, _ = model.policy.actor.get_action_dist_params(torch.as_tensor(x))
    mu, std = mu.numpy(), np.exp(log_std.numpy())
    np.testing.assert_allclose(loc, mu, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(scale, std, rtol=1e-5, atol=1e-9)
    assert np.isclose(scale.min(), np.exp(-20.0)) and np.isclose(scale.max(), np.exp(2.0))


def test_stochastic_sac_actions_are_squashed_gaussian_samples(tmp_path):
    model, vn = _sac_model(sharpen=False)  # std about 1: samples spread, rarely saturate
    policy = load_run(_run_folder(tmp_path / "run", model, vn), seed=3)
    obs = np.repeat(random_step_observations(TransportConfig(), n=1), 20000, axis=0)
    a = policy.predict(obs, deterministic=False)[0]
    loc, scale = policy.actor.loc_scale(policy.normalize(obs[:1]))
    u = np.arctanh(np.clip(a, -1 + 1e-7, 1 - 1e-7))  # bounds [-1, 1]: mid 0, half 1
    inside = np.abs(loc[0]) + 4 * scale[0] < 4.0  # samples whose tanh is rarely clipped
    assert inside.sum() >= 3 and np.all(scale[0] > 0.5)
    z = (u[:, inside] - loc[0, inside]) / scale[0, inside]
    assert np.all(np.abs(z.mean(axis=0)) < 0.05) and np.all(np.abs(z.std(axis=0) - 1) < 0.05)


# --------------------------------------------------------------------------- bad policy files
def _edit_policy(run: Path, edit) -> None:
    path = run / "policy_best.npz"
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    edit(arrays)
    np.savez(path, **arrays)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    model, vn = _sac_model(net_arch=(8,))
    return _run_folder(tmp_path_factory.mktemp("sac") / "run", model, vn)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda a: a.update(output_weight=a["output_weight"][:6]),
         r"output_weight must be a float array of shape \(12, 8\), got float32 \(6, 8\)"),
        (lambda a: a.update(hidden_0_bias=np.zeros(9, np.float32)),
         r"hidden_0_bias must be a float array of shape \(8,\)"),
        (lambda a: a.pop("output_bias"), r"\['output_bias'\] missing"),
        (edit_architecture(policy="TanhNormalMlp"),
         r"distribution = 'squashed_gaussian' \(supported: 'tanh_normal'\)"),
        (edit_architecture(policy="MlpPolicy"),
         r"activation = 'relu' \(supported: 'tanh'\)"),
        (edit_architecture(distribution="tanh_normal"),
         r"distribution = 'tanh_normal' \(supported: 'squashed_gaussian'\)"),
        (edit_architecture(log_std_max=None), r"log_std_min and log_std_max must be finite numbers"),
        (edit_architecture(log_std_min=3.0), r"-30 <= log_std_min < log_std_max <= 10.*\[3.0, 2.0\]"),
        (edit_architecture(activation="gelu"), r"activation = 'gelu' \(supported: \['tanh', 'relu'\]\)"),
    ],
)  # fmt: skip
def test_a_bad_sac_policy_file_is_refused_naming_it(sac_run, tmp_path, edit, message):
    run = tmp_path / "run"
    run.mkdir()
    for p in sac_run.iterdir():
        (run / p.name).write_bytes(p.read_bytes())
    _edit_policy(run, edit)
    with pytest.raises(ValueError, match=message) as info:
        load_run(run)
    assert "policy_best.npz" in str(info.value)


def test_a_tanh_normal_file_read_as_a_sac_file_is_refused(sac_run, tmp_path):
    """A BenchMARL-style file whose header says SquashedGaussianMlp lacks the log-std bounds."""
    run = tmp_path / "run"
    run.mkdir()
    for p in sac_run.iterdir():
        (run / p.name).write_bytes(p.read_bytes())

    def as_tanh_normal(arrays):
        arch = json.loads(str(arrays["architecture"]))
        for key in ("log_std_min", "log_std_max"):
            arch.pop(key)
        arch.update(scale_shift=0.5, scale_min=1e-4, scale_lb=1e-4, tanh_eps=1e-6)
        arrays["architecture"] = np.array(json.dumps(arch))

    _edit_policy(run, as_tanh_normal)
    with pytest.raises(ValueError, match=r"policy_best\.npz: architecture: log_std_min"):
        load_run(run)


# --------------------------------------------------------------------------- the trainer
def _args(tmp_path, **kw):
    from training.train_ppo import Args

    options = {
        "mode": "sac", "seed": 1, "out": tmp_path / "sac-run",
        "total_timesteps": 192, "n_envs": 4, "eval_freq": 96, "checkpoint_freq": 96,
        "progress_bar": False, "env_kwargs": json.dumps({"episode_seconds": 1.0}),
    }  # fmt: skip
    return Args(**{**options, **kw})


def _tiny_config(tmp_path, **changes):
    hp = {"n_envs": 4, "buffer_size": 1000, "batch_size": 16, "learning_rate": 1e-3,
          "gamma": 0.98, "tau": 0.01, "train_freq": 1, "gradient_steps": 2,
          "learning_starts": 32, "net_arch": [16, 16], "ent_coef": "auto",
          "total_timesteps": 192, "eval_freq": 96, "n_eval_episodes": 2, **changes}  # fmt: skip
    hp = {k: v for k, v in hp.items() if v is not KeyError}
    path = tmp_path / f"sac-{len(list(tmp_path.glob('sac-*.json')))}.json"
    path.write_text(json.dumps(hp))
    return path


def test_sac_trains_exports_resumes_and_is_compared(tmp_path):
    from training.compare import main as compare
    from training.train_ppo import EVAL_ENV_SEED, main

    cfg = _tiny_config(tmp_path)
    out = main(_args(tmp_path, config=cfg))
    names = {p.name for p in out.iterdir()}
    assert {"args.json", "policy_best.npz", "policy_final.npz", "normalization_best.npz",
            "normalization_final.npz", "evaluations.npz", "eval_log.csv", "train_summary.json",
            "final_model.zip", "best_model.zip", "vecnormalize.pkl", "vecnormalize_best.pkl",
            "checkpoints"} == names  # fmt: skip
    record = runs.read_record(out)
    assert (record["mode"], record["algorithm"]) == ("single", "sac")
    assert "backend" not in record and "backend" not in record["args"]
    assert (record["label"], record["group_name"]) == ("SAC single", "sac")
    assert record["hyperparameters"]["gradient_steps"] == 2
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["env_steps"] == summary["sb3_timesteps"] >= 192
    # The final export is the trained model's deterministic predict, with its statistics.
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import VecNormalize

    model = SAC.load(out / "final_model.zip", device="cpu")
    import pickle

    with open(out / "vecnormalize.pkl", "rb") as f:  # our own run's pickle
        vn: VecNormalize = pickle.load(f)
    obs = random_step_observations(TransportConfig(episode_seconds=1.0), n=64)
    final = load_run(out, best=False)
    ref = np.asarray(model.predict(vn.normalize_obs(obs), deterministic=True)[0])
    np.testing.assert_allclose(final.predict(obs)[0], ref, rtol=0, atol=1e-5)
    # The training-time evaluations played the exported policy on EVAL_ENV_SEED + seed + k.
    from training.evaluation import evaluate_policy_on

    best = load_run(out)
    with np.load(out / "evaluations.npz") as log:
        returns = log["results"]
        assert returns.shape == (len(log["timesteps"]), 2) and len(log["timesteps"]) == 2
    res = evaluate_policy_on(best, best.config, [EVAL_ENV_SEED + 1 + k for k in range(2)])
    np.testing.assert_allclose(res.returns, returns[int(np.argmax(returns.mean(axis=1)))],
                               rtol=1e-9)  # fmt: skip
    # Resume from the checkpoint continues in the run's own folder.
    ckpt = out / "checkpoints" / "rl_model_96_steps.zip"
    main(_args(tmp_path, config=cfg, resume=ckpt, total_timesteps=288))
    assert json.loads((out / "train_summary.json").read_text())["env_steps"] >= 288
    assert runs.read_record(out)["resumed_from"][0]["env_steps"] == 96
    # compare plays the run beside the baselines on 2 episodes.
    rows = compare(["--runs", str(out), "--episodes", "2", "--no-plots",
                    "--out", str(tmp_path / "cmp")])  # fmt: skip
    mine = [r for r in rows if r["policy"].startswith(record["label"])]
    assert len(mine) == 1 and mine[0]["episodes"] == 3  # the paper's episode + 2
    assert np.isfinite(mine[0]["mean_tracking_error"])


def test_a_sac_resume_refuses_another_runs_settings(tmp_path):
    from training.train_ppo import main, prepare

    cfg = _tiny_config(tmp_path, total_timesteps=96, eval_freq=96)
    out = main(_args(tmp_path, config=cfg, total_timesteps=96, eval_freq=96))
    ckpt = out / "final_model.zip"
    other = _tiny_config(tmp_path, total_timesteps=96, eval_freq=96, tau=0.02)
    with pytest.raises(ValueError, match=r"hyperparameter tau: recorded 0.01, now 0.02"):
        prepare(_args(tmp_path, config=other, resume=ckpt, total_timesteps=200))
    # A PPO single invocation on a SAC run: its algorithm differs from the record.
    with pytest.raises(ValueError, match=r"algorithm: recorded 'sac', now None"):
        prepare(_args(tmp_path, mode="single", resume=ckpt, total_timesteps=200))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"n_steps": 64}, r"unknown hyperparameter\(s\) \['n_steps'\] for SAC \(mode sac\)"),
        ({"tau": KeyError}, r"missing hyperparameter\(s\) \['tau'\] for SAC"),
        ({"tau": 0.0}, r"tau \(from .*\) must be"),
        ({"gradient_steps": 0}, r"gradient_steps \(from .*\) must be >= 1, got 0"),
        ({"train_freq": [1, "episode"]}, r"train_freq \(from .*\) must be an integer"),
        ({"ent_coef": "automatic"}, r"ent_coef .* must be \"auto\", \"auto_<initial value > 0>\""),
        ({"ent_coef": "auto_0"}, r"ent_coef .* must be \"auto\""),
        ({"ent_coef": -0.1}, r"ent_coef \(from .*\) must be"),
        ({"buffer_size": 8}, r"buffer_size .* = 8 must be >= n_envs \(4\) and >= batch_size \(16\)"),
        ({"buffer_size": 2**25}, r"buffer_size .* must be <= 16777216"),
        ({"net_arch": {"pi": [8], "vf": [8]}}, r"net_arch .* must be a list of layer sizes"),
    ],
)  # fmt: skip
def test_bad_sac_hyperparameters_are_refused_before_anything_is_written(tmp_path, changes, message):
    from training.train_ppo import prepare

    with pytest.raises(ValueError, match=message):
        prepare(_args(tmp_path, config=_tiny_config(tmp_path, **changes)))
    assert not (tmp_path / "sac-run").exists()


def test_the_shipped_sac_config(tmp_path):
    from training.train_ppo import prepare
    from training.trainers.sb3.checks import SAC_REQUIRED_HP

    plan = prepare(_args(tmp_path, config=None, total_timesteps=None, n_envs=None,
                         eval_freq=None))  # fmt: skip
    assert set(plan.hp) == set(SAC_REQUIRED_HP)
    assert (plan.hp["n_envs"], plan.hp["batch_size"], plan.hp["gradient_steps"]) == (128, 256, 16)
    with pytest.raises(ValueError, match=r"unknown hyperparameter\(s\) \['buffer_size'"):
        prepare(_args(tmp_path, mode="single", config=_tiny_config(tmp_path)))


def test_there_is_no_backend_option(capsys):
    """SAC runs on stable-baselines3 only (SBX was dropped: docs/guide/training.md)."""
    from training.train_ppo import Args, build_parser

    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["--mode", "sac", "--backend", "sbx"])
    assert info.value.code == 2
    assert "unrecognized arguments: --backend sbx" in capsys.readouterr().err
    with pytest.raises(TypeError, match="backend"):
        Args(mode="sac", backend="sb3")
