"""The recurrent mode (issue 22, section 3): sb3-contrib's RecurrentPPO (MlpLstmPolicy) exported
as data, its numpy LSTM equal to the torch policy over whole episodes (state carried, reset at
episode starts), in load_run, the evaluation loop, compare and render; bad files and bad
hyperparameters refused naming what was expected."""

import json
from pathlib import Path

import numpy as np
import pytest
from policy_files import edit_architecture

from cotransport_env import CoTransportEnv, TransportConfig
from training import runs
from training.evaluation import evaluate_policy_on, evaluation_suite
from training.policies import load_run
from training.trainers.sb3.checks import LABELS
from training.trainers.sb3.export import export_policy

SHORT = TransportConfig(episode_seconds=1.0)  # 20 steps: several episodes in one rollout


def _model(seed=0, hidden=16, layers=1, shared=False, steps=256):
    """A RecurrentPPO trained for a few steps (weights off their initialisation) and its
    VecNormalize (non-trivial statistics); the action head is scaled so that clipping and the
    LSTM state both matter."""
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.vec_env import VecNormalize

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    torch.set_num_threads(1)
    vn = VecNormalize(CoTransportSB3VecEnv(num_envs=2, config=SHORT), gamma=0.98)
    vn.seed(seed)
    kwargs = {"lstm_hidden_size": hidden, "n_lstm_layers": layers, "net_arch": [16],
              "log_std_init": -1.0, "shared_lstm": shared, "enable_critic_lstm": not shared}  # fmt: skip
    model = RecurrentPPO("MlpLstmPolicy", vn, n_steps=32, batch_size=32, n_epochs=2,
                         seed=seed, device="cpu", policy_kwargs=kwargs)  # fmt: skip
    model.learn(steps)
    vn.training = False  # the statistics stay those exported
    with torch.no_grad():
        model.policy.action_net.weight.mul_(8.0)
        model.policy.action_net.bias.copy_(torch.linspace(-1.2, 1.2, 6))
        model.policy.lstm_actor.weight_hh_l0.mul_(3.0)
    return model, vn


def _write_run(folder: Path, model, vn, mode="recurrent", config=None) -> Path:
    folder.mkdir(parents=True)
    for tag in runs.TAGS:
        export_policy(model, vn, folder, tag)
    record = runs.make_record(mode=mode, config=config or TransportConfig(),
                              label=LABELS[mode], group_name=mode, seeds_used=[])  # fmt: skip
    runs.write_record(folder, record)
    return folder


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    model, vn = _model()
    return _write_run(tmp_path_factory.mktemp("runs") / "recurrent", model, vn), model, vn


def _torch_episode(model, vn, config, seed) -> tuple[float, int]:
    """One episode of the torch policy in a single env, its state carried: (return, steps)."""
    env = CoTransportEnv(config=config)
    obs, _ = env.reset(seed=seed)
    state, start, total, steps = None, np.array([True]), 0.0, 0
    while True:
        action, state = model.predict(vn.normalize_obs(obs[None]), state=state,
                                      episode_start=start, deterministic=True)  # fmt: skip
        start = np.array([False])
        obs, reward, term, trunc, _ = env.step(action[0])
        total, steps = total + reward, steps + 1
        if term or trunc:
            return total, steps


# ------------------------------------------------------------------------- numpy == torch
@pytest.mark.parametrize(("layers", "shared"), [(1, False), (2, True)])
def test_the_numpy_lstm_is_the_torch_policy_over_whole_episodes(tmp_path, layers, shared):
    """Batched episodes of the default task (20 s) and beyond, with SB3's autoreset: at every
    step the deterministic action and (h, c) of load_run's numpy policy equal RecurrentPPO's
    predict(obs, state, episode_start) to 1e-5; the state and its resets change the actions, so
    a policy that dropped either would fail here."""
    from cotransport_env.sb3 import CoTransportSB3VecEnv

    model, vn = _model(seed=layers, layers=layers, shared=shared)
    policy = load_run(_write_run(tmp_path / "run", model, vn))
    assert policy.recurrent and policy.actor.layers == layers
    config = TransportConfig()
    env = CoTransportSB3VecEnv(num_envs=3, config=config)
    env.seed(5)
    obs = env.reset()
    start = np.ones(3, dtype=bool)
    torch_state = numpy_state = never_reset = None
    worst, stateless_gap, reset_gap, resets, clipped = 0.0, 0.0, 0.0, 0, False
    for _ in range(config.episode_steps + 40):
        ref, torch_state = model.predict(vn.normalize_obs(obs), state=torch_state,
                                         episode_start=start, deterministic=True)  # fmt: skip
        before = numpy_state
        act, numpy_state = policy.predict(obs, numpy_state, start)
        worst = max(worst, float(np.abs(act - ref).max()))
        # h lies in (-1, 1); the cell c accumulates (|c| grows up to 1 a step): relative there
        np.testing.assert_allclose(numpy_state[0], torch_state[0], rtol=0, atol=1e-5)
        np.testing.assert_allclose(numpy_state[1], torch_state[1], rtol=1e-5, atol=1e-5)
        clipped = clipped or bool(np.any(np.abs(ref) == 1.0))
        stateless = policy.predict(obs, None, None)[0]  # from zeros at every step
        stateless_gap = max(stateless_gap, float(np.abs(stateless - ref).max()))
        if resets:  # a policy that never resets its state, after the first reset
            kept, never_reset = policy.predict(obs, never_reset, None)
            reset_gap = max(reset_gap, float(np.abs(kept - ref).max()))
        else:
            never_reset = numpy_state
        # one observation with its own row of the state: the batch's row
        row = None if before is None else tuple(s[:, 1:2] for s in before)
        one, _ = policy.predict(obs[1], row, start[1:2])
        np.testing.assert_allclose(one, act[1], rtol=0, atol=1e-6)
        obs, _, dones, _ = env.step(ref)
        start = dones
        resets += int(dones.any())
    assert resets >= 1  # the full episode ended (truncated at 400 steps, or lost before)
    assert worst < 1e-5, worst
    assert act.dtype == np.float32 and clipped  # SB3's clipping to the bounds was exercised
    assert stateless_gap > 1e-2 and reset_gap > 1e-3, (stateless_gap, reset_gap)


def test_the_evaluation_loop_carries_the_state_within_each_episode(trained):
    """evaluate_policy_on (the training-time evaluation and compare's loop) plays each batched
    episode as the torch policy does alone, its state carried from step to step."""
    folder, model, vn = trained
    policy = load_run(folder)
    seeds = [7, 8, 9]
    res = evaluate_policy_on(policy, SHORT, seeds)
    expected = [_torch_episode(model, vn, SHORT, s) for s in seeds]
    np.testing.assert_allclose(res.returns, [r for r, _ in expected], rtol=1e-5)
    assert [int(np.isfinite(e).sum()) for e in res.tracking_error] == [n for _, n in expected]

    class Forgetful:  # the same policy, its state dropped at every step
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return policy.predict(obs, None, None, deterministic)[0], None

    forgot = evaluate_policy_on(Forgetful(), SHORT, seeds).returns
    assert np.abs(forgot - res.returns).max() > 1e-3 * np.abs(res.returns).max()


def test_load_run_round_trip_and_seeded_samples(trained, tmp_path):
    folder, model, vn = trained
    best, final = load_run(folder), load_run(folder, best=False)
    record = runs.read_record(folder)
    assert record["mode"] == "recurrent" and best.mode == "recurrent" and final.recurrent
    arch = best.actor.architecture
    assert arch["policy"] == runs.LSTM_POLICY == "MlpLstmPolicy"
    assert (arch["lstm_hidden_size"], arch["lstm_layers"], arch["state_reset"]) == (16, 1, "zeros")
    with np.load(folder / "policy_best.npz", allow_pickle=False) as f:
        names = set(f.files)
        np.testing.assert_array_equal(
            f["lstm_0_weight_hh"], model.policy.lstm_actor.weight_hh_l0.detach().numpy()
        )
    assert {f"lstm_0_{n}" for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")} <= names
    assert not [p.name for p in folder.iterdir() if p.suffix not in (".json", ".npz")]
    obs = np.repeat(CoTransportEnv().reset(seed=0)[0][None], 2000, axis=0)
    a, sa = load_run(folder, seed=3).predict(obs, deterministic=False)
    b, sb = load_run(folder, seed=3).predict(obs, deterministic=False)
    np.testing.assert_array_equal(a, b)
    mean, state = best.predict(obs[:1])
    # the noise is in the action only, not in h (equal up to the batch's float32 sums)
    np.testing.assert_allclose(sa[0], np.repeat(state[0], 2000, axis=1), rtol=0, atol=1e-6)
    # mean + exp(log_std) * N(0, 1) from the policy's own generator, clipped to the bounds
    noise = np.random.default_rng(3).standard_normal(a.shape).astype(np.float32)
    latent, _ = best.actor.step(best.normalize(obs[:1]), best.actor.initial_state(1))
    mu = best.actor.head.mean(latent)  # the Gaussian's mean, before clipping
    np.testing.assert_allclose(np.clip(mu, -1, 1), mean, atol=1e-6)
    expected = np.clip(mu + np.exp(best.actor.log_std) * noise, -1, 1)
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-5)
    assert 0.2 < np.std(a - mean) < 0.5 and np.any(np.abs(mu) > 1)  # noise, clipping


# ------------------------------------------------------------------------- compare, render
def test_compare_plays_the_run_with_its_state_on_two_episodes(trained, tmp_path):
    from training.compare import main as compare

    folder, model, vn = trained
    rows = compare(["--runs", str(folder), "--episodes", "2", "--no-plots",
                    "--bootstrap-reps", "100", "--out", str(tmp_path / "c")])  # fmt: skip
    (row,) = [r for r in rows if r["policy"].startswith("PPO recurrent")]
    assert row["episodes"] == 3  # the paper's episode and two random ones
    suite = evaluation_suite(n_random=2)
    expected = [_torch_episode(model, vn, cfg, s)[0]
                for cfg, seeds in suite.groups.values() for s in seeds]  # fmt: skip
    assert row["mean_return"] == pytest.approx(np.mean(expected), rel=1e-5)
    assert "PPO recurrent" in (tmp_path / "c" / "results.md").read_text()


def test_render_carries_the_state_through_its_rollout(trained, tmp_path):
    from training import render

    folder, model, vn = trained
    policy = load_run(folder)
    env = CoTransportEnv(config=SHORT)
    act = render._run_action_fn(policy, env, str(folder))
    obs, _ = env.reset(seed=4)
    state, start = None, np.array([True])
    for _ in range(10):
        ref, state = model.predict(vn.normalize_obs(obs[None]), state=state,
                                   episode_start=start, deterministic=True)  # fmt: skip
        start = np.array([False])
        a = act(obs)
        np.testing.assert_allclose(a, ref[0], rtol=0, atol=1e-5)
        obs, *_ = env.step(a)
    summary = render.main(["--policy", str(folder), "--out", str(tmp_path / "r.gif"),
                           "--steps", "3"])  # fmt: skip
    assert summary["steps"] == 3


# ------------------------------------------------------------------------- bad input
def _edit_policy(folder: Path, dest: Path, edit) -> Path:
    dest.mkdir()
    for p in folder.iterdir():
        (dest / p.name).write_bytes(p.read_bytes())
    with np.load(dest / "policy_best.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    edit(arrays)
    np.savez(dest / "policy_best.npz", **arrays)
    return dest


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda a: a.update(lstm_0_weight_hh=np.zeros((64, 17), np.float32)),
         r"lstm_0_weight_hh must be a float array of shape \(64, 16\), got float32 \(64, 17\)"),
        (lambda a: a.update(lstm_0_weight_ih=np.zeros((64, 12), np.float32)),
         r"lstm_0_weight_ih must be a float array of shape \(64, 14\)"),
        (lambda a: a.update(lstm_0_bias_ih=np.zeros(64, np.int64)),
         r"lstm_0_bias_ih must be a float array of shape \(64,\), got int64"),
        (lambda a: a.pop("lstm_0_bias_hh"),
         r"LSTM arrays \[\] unexpected, \['lstm_0_bias_hh'\] missing \(an LSTM of 1 layer"),
        (lambda a: a.update(lstm_1_weight_ih=np.zeros((64, 16), np.float32)),
         r"LSTM arrays \['lstm_1_weight_ih'\] unexpected, \[\] missing"),
        (edit_architecture(lstm_layers=2), r"\[\] unexpected, \['lstm_1_bias_hh', 'lstm_1_bias_ih'"),
        (edit_architecture(lstm_hidden_size=8), r"lstm_0_weight_ih must be a float array of shape \(32, 14\)"),
        (edit_architecture(lstm_hidden_size=4096), r"lstm_hidden_size 4096 \(1\.\.1024\)"),
        (edit_architecture(lstm_layers=0), r"lstm_layers 0 \(1\.\.4\)"),
        (edit_architecture(state_reset="carry"), r"state_reset = 'carry' \(supported: 'zeros'\)"),
        (lambda a: a.update(lstm_0_weight_hh=np.full((64, 16), np.nan, np.float32)),
         "lstm_0_weight_hh holds NaN or infinity"),
        (lambda a: a.update(hidden_0_weight=np.zeros((16, 15), np.float32)),
         r"\(the network on the LSTM's output\): hidden_0_weight must be a float array of "
         r"shape \(16, 16\)"),
        (lambda a: a.pop("log_std"), r"unexpected, \['log_std'\] missing"),
    ],
)  # fmt: skip
def test_a_bad_recurrent_policy_file_is_refused_naming_it(trained, tmp_path, edit, message):
    folder, _, _ = trained
    run = _edit_policy(folder, tmp_path / "run", edit)
    with pytest.raises(ValueError, match=message) as info:
        load_run(run)
    assert str(info.value).startswith(str(run / "policy_best.npz"))


def test_a_recurrent_file_where_a_feed_forward_one_is_expected_and_back(trained, tmp_path):
    from stable_baselines3 import PPO

    from cotransport_env.sb3 import CoTransportSB3VecEnv

    folder, _, _ = trained
    run = _edit_policy(folder, tmp_path / "single", lambda a: None)
    record = json.loads((run / "args.json").read_text())
    (run / "args.json").write_text(json.dumps({**record, "mode": "single"}))
    with pytest.raises(ValueError, match=r"policy_best\.npz: a recurrent policy \(MlpLstmPolicy\), "
                       r"but the run's mode 'single' \(args\.json\) expects a feed-forward one"):  # fmt: skip
        load_run(run)
    # The feed-forward reader (what trainers of MlpPolicy files and older readers call) refuses
    # the file from its architecture.
    with np.load(folder / "policy_best.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    with pytest.raises(ValueError, match=r"x\.npz: a recurrent policy \(MlpLstmPolicy: an LSTM"):
        runs.MlpActor.from_arrays(arrays, "x.npz")
    # An MlpPolicy file in a recurrent run.
    ppo = PPO("MlpPolicy", CoTransportSB3VecEnv(num_envs=1), device="cpu",
              policy_kwargs={"net_arch": [8]})  # fmt: skip
    other = tmp_path / "ff"
    other.mkdir()
    export_policy(ppo, None, other, "best")
    runs.write_record(other, runs.make_record(mode="recurrent", config=TransportConfig(),
                                              label="PPO recurrent", group_name="recurrent",
                                              seeds_used=[]))  # fmt: skip
    with pytest.raises(ValueError, match=r"policy_best\.npz: a feed-forward policy \(MlpPolicy\), "
                       r"but the run's mode 'recurrent' \(args\.json\) expects a recurrent one"):  # fmt: skip
        load_run(other)
    with np.load(other / "policy_best.npz", allow_pickle=False) as f:
        ff = {k: f[k] for k in f.files}
    with pytest.raises(ValueError, match=r"y: a feed-forward policy .*'MlpPolicy'.*recurrent"):
        runs.LstmActor.from_arrays(ff, "y")


def test_recurrent_arrays_go_through_the_header_checks(trained, tmp_path):
    import io
    import zipfile

    folder, _, _ = trained

    def add(run, name, shape):
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            buf, {"fortran_order": False, "shape": shape, "descr": "<f4"}
        )
        with zipfile.ZipFile(run / "policy_best.npz", "a") as z:
            z.writestr(f"{name}.npy", buf.getvalue())

    big = _edit_policy(folder, tmp_path / "big", lambda a: a.pop("lstm_0_weight_hh"))
    add(big, "lstm_0_weight_hh", (2**16, 2**14))
    with pytest.raises(ValueError, match=r"lstm_0_weight_hh: declares \(65536, 16384\) float32 "
                       r"\(4096 MiB\)"):  # fmt: skip
        load_run(big)
    for name in ("lstm_12_weight_ih", "lstm_0_weight_xx", "lstm_0_state"):
        odd = _edit_policy(folder, tmp_path / name, lambda a: None)
        add(odd, name, (4,))
        with pytest.raises(ValueError, match=rf"policy_best\.npz.*unexpected member '{name}\.npy'"):
            load_run(odd)


def test_a_bad_state_or_episode_start_is_refused_saying_the_shapes(trained):
    folder, _, _ = trained
    policy = load_run(folder)
    obs = np.stack([CoTransportEnv().reset(seed=s)[0] for s in range(3)])
    _, (h, c) = policy.predict(obs)
    assert h.shape == c.shape == (1, 3, 16) and h.dtype == np.float32
    with pytest.raises(ValueError, match=r"two arrays of shape \(1, 3, 16\) \(layers, batch, "
                       r"hidden\), got \(1, 2, 16\) and \(1, 3, 16\)"):  # fmt: skip
        policy.predict(obs, (h[:, :2], c))
    with pytest.raises(ValueError, match=r"must be None or \(h, c\).*got ndarray"):
        policy.predict(obs, h)
    with pytest.raises(ValueError, match=r"episode_start must be None or 3 booleans"):
        policy.predict(obs, (h, c), np.array([True, False]))
    with pytest.raises(ValueError, match="holds NaN"):
        policy.predict(obs, (h * np.nan, c))
    # episode_start resets exactly its rows
    a, _ = policy.predict(obs, (h, c), np.array([True, False, False]))
    fresh, _ = policy.predict(obs, None)
    carried, _ = policy.predict(obs, (h, c))
    np.testing.assert_array_equal(a[0], fresh[0])
    np.testing.assert_array_equal(a[1:], carried[1:])
    assert np.abs(fresh[1:] - carried[1:]).max() > 1e-3


# ------------------------------------------------------------------------- hyperparameters
@pytest.mark.parametrize(
    ("mode", "change", "message"),
    [
        ("recurrent", {"lstm_hidden_size": None}, r"missing hyperparameter\(s\) \['lstm_hidden_size'\]"),
        ("single", {"lstm_hidden_size": 64}, r"lstm_hidden_size applies to mode\(s\) \['recurrent'\] only"),
        ("recurrent", {"lstm_hidden_size": 0}, r"lstm_hidden_size \(from .*\) must be >= 1, got 0"),
        ("recurrent", {"lstm_hidden_size": 2048}, r"lstm_hidden_size .* must be <= 1024, got 2048"),
        ("recurrent", {"n_lstm_layers": 5}, r"n_lstm_layers .* must be <= 4, got 5"),
        ("recurrent", {"shared_lstm": "yes"}, r"shared_lstm .* must be true or false, got 'yes'"),
    ],
)  # fmt: skip
def test_bad_recurrent_hyperparameters_are_refused(tmp_path, mode, change, message):
    from training.train_ppo import CONFIG_DIR, Args, load_hyperparameters

    hp = json.loads((CONFIG_DIR / f"{mode}.json").read_text())
    hp.update({k: v for k, v in change.items() if v is not None})
    for k in [k for k, v in change.items() if v is None]:
        hp.pop(k)
    path = tmp_path / "hp.json"
    path.write_text(json.dumps(hp))
    with pytest.raises(ValueError, match=message):
        load_hyperparameters(Args(mode=mode, config=path))


def test_the_shipped_recurrent_config_gives_sb3_contrib_its_lstm():
    from training.train_ppo import Args, load_hyperparameters
    from training.trainers.sb3.checks import policy_kwargs

    hp = load_hyperparameters(Args(mode="recurrent"))
    kwargs = policy_kwargs("recurrent", hp, TransportConfig())
    assert kwargs == {"net_arch": [64], "log_std_init": -1.0, "lstm_hidden_size": 64,
                      "n_lstm_layers": 1, "shared_lstm": False, "enable_critic_lstm": True}  # fmt: skip
