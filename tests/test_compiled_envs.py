"""Every env gives the same episodes with the compiled kernel and with the numpy reference.

tests/test_compiled.py holds the kernels equal to the numpy core array by array; this file
holds the envs built on them equal, through their public API: observations, rewards, flags
and every info entry, over seeded rollouts with many episode ends, in the nominal task and
in every scenario of cotransport_env.task.
"""

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from cotransport_env import CircleCommand, CoTransportEnv, cotransport_v1
from cotransport_env.vector_env import CoTransportVectorEnv

pytest.importorskip("numba")


@pytest.fixture(autouse=True)
def _numba_enabled(monkeypatch):
    monkeypatch.delenv("COTRANSPORT_DISABLE_NUMBA", raising=False)


TOL = 1e-12
CONFIGS = [
    {},
    {"dim": 3, "n_robots": 5, "command": "lissajous", "max_separation": 1.5},
    {"dim": 1, "n_robots": 2, "command": "random_smooth", "action_penalty": 0.2},
    {"n_robots": 8, "command": "constant", "penetration_penalty": 1.0, "lost_contact_seconds": 1.0},
    {"command": "paper", "start": "paper", "max_separation": 2.0},
]
# Every scenario, alone and combined (hard), with short failure windows so that robots fail
# before random actions lose the object.
SCENARIO_CONFIGS = [
    {"scenario": "hard", "failure_window": (0.0, 0.1)},
    {
        "scenario": "hard",
        "dim": 3,
        "n_robots": 4,
        "command": "lissajous",
        "failure_window": (0.0, 0.2),
    },
    {"scenario": "noisy", "dim": 1, "n_robots": 2, "command": "random_smooth"},
    {"scenario": "delayed", "action_delay": (0, 2), "command": "constant", "n_robots": 5},
    {"scenario": "disturbed", "command": "paper", "start": "paper", "max_separation": 2.0},
    {"scenario": "failure", "failure_window": (0.0, 0.1), "dim": 3, "n_robots": 4},
    {"scenario": "mismatch", "dim": 1, "n_robots": 3, "action_penalty": 0.2},
]


def same(a, b, where):
    if isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            same(x, y, f"{where}[{k}]")
        return
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            same(a[k], b[k], f"{where}[{k!r}]")
        return
    if isinstance(a, str | bool | np.bool_) or (isinstance(a, np.ndarray) and a.dtype != float):
        assert type(a) is type(b), where
        np.testing.assert_array_equal(a, b, err_msg=where)
        return
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, where
    assert np.all(np.abs(a - b) <= TOL * (1 + np.abs(a))), f"{where}: {a} vs {b}"


@pytest.mark.parametrize("kwargs", CONFIGS + SCENARIO_CONFIGS)
def test_single_env_backends_agree(kwargs):
    envs = [CoTransportEnv(backend=b, **kwargs) for b in ("numpy", "numba")]
    assert [e.sim.backend for e in envs] == ["numpy", "numba"]
    rng = np.random.default_rng(0)
    out = [e.reset(seed=11) for e in envs]
    same(out[0], out[1], "reset")
    ends = 0
    for t in range(400):
        a = rng.uniform(-1.5, 1.5, envs[0].action_space.shape)
        out = [e.step(a) for e in envs]
        same(list(out[0]), list(out[1]), f"step {t}")
        if out[0][2] or out[0][3]:
            ends += 1
            same(envs[0].reset(), envs[1].reset(), f"reset {t}")
    assert ends >= 2


@pytest.mark.parametrize("mode", list(AutoresetMode))
@pytest.mark.parametrize("kwargs", CONFIGS + SCENARIO_CONFIGS)
def test_vector_env_backends_agree(kwargs, mode):
    envs = [
        CoTransportVectorEnv(6, backend=b, autoreset_mode=mode, **kwargs)
        for b in ("numpy", "numba")
    ]
    rng = np.random.default_rng(1)
    out = [e.reset(seed=3) for e in envs]
    same(list(out[0]), list(out[1]), "reset")
    ends = 0
    for t in range(250):
        a = rng.uniform(-1.5, 1.5, envs[0].action_space.shape)
        out = [e.step(a) for e in envs]
        r0, r1 = list(out[0]), list(out[1])
        for k in (0, 1, 2, 3):
            same(r0[k], r1[k], f"step {t} item {k}")
        i0, i1 = r0[4], r1[4]
        assert list(i0) == list(i1)
        for key in i0:
            if key in ("final_obs", "final_info"):
                for k in np.flatnonzero(i0["_" + key]):
                    same(
                        i0[key][k] if key == "final_obs" else i0[key],
                        i1[key][k] if key == "final_obs" else i1[key],
                        f"{key} {t}",
                    )
            else:
                same(i0[key], i1[key], f"step {t} info {key}")
        ended = r0[2] | r0[3]
        ends += int(ended.sum())
        if mode == AutoresetMode.DISABLED and ended.any():
            out = [e.reset(options={"reset_mask": ended}) for e in envs]
            same(list(out[0]), list(out[1]), f"masked reset {t}")
    assert ends >= 3


@pytest.mark.parametrize(
    ("observe_others", "kwargs"),
    [
        (False, {}),
        (True, {"dim": 3, "n_robots": 4, "command": "lissajous"}),
        (False, {"scenario": "hard", "failure_window": (0.0, 0.1)}),
        (True, {"scenario": "hard", "dim": 3, "n_robots": 4}),
    ],
)
def test_parallel_env_backends_agree(observe_others, kwargs):
    envs = [
        cotransport_v1.parallel_env(
            backend=b, observe_others=observe_others, max_separation=1.5, **kwargs
        )
        for b in ("numpy", "numba")
    ]
    rng = np.random.default_rng(2)
    out = [e.reset(seed=5) for e in envs]
    same(list(out[0]), list(out[1]), "reset")
    for t in range(300):
        dim = envs[0].config.dim
        acts = {a: rng.uniform(-1.5, 1.5, dim) for a in envs[0].possible_agents}
        out = [e.step(acts) for e in envs]
        same(list(out[0]), list(out[1]), f"step {t}")
        np.testing.assert_allclose(envs[0].state(), envs[1].state(), rtol=0, atol=TOL * 10)
        if not envs[0].agents:
            same(list(envs[0].reset()), list(envs[1].reset()), "reset")


def test_backend_choice_and_errors(monkeypatch):
    from cotransport_env import compiled

    class Mine(CircleCommand):  # user code: the compiled path does not cover it
        pass

    monkeypatch.setattr(compiled, "_warned", set())  # warned once per reason and process
    with pytest.warns(compiled.BackendFallbackWarning, match="Mine is not a built-in") as caught:
        assert CoTransportEnv(command=Mine()).sim.backend == "numpy"
    assert caught[0].filename == __file__  # points at the caller
    assert CoTransportEnv().sim.backend == "numba"
    for scenario in ("noisy", "hard"):  # the built-in scenarios are compiled
        assert CoTransportEnv(scenario=scenario).sim.backend == "numba"
        assert CoTransportVectorEnv(2, scenario=scenario).sim.backend == "numba"
    with pytest.raises(ValueError, match=r"backend='numba' cannot run this config.*Mine"):
        CoTransportEnv(command=Mine(), backend="numba")
    with pytest.raises(ValueError, match="backend must be"):
        CoTransportEnv(backend="fortran")
    from cotransport_env import compiled

    previous = compiled.set_default_backend("numpy")
    try:
        assert CoTransportVectorEnv(2).sim.backend == "numpy"
    finally:
        compiled.set_default_backend(previous)


def test_aec_env_backends_agree():
    envs = [cotransport_v1.env(backend=b, max_separation=1.5) for b in ("numpy", "numba")]
    for e in envs:
        e.reset(seed=4)
    rng = np.random.default_rng(3)
    for t in range(600):
        if not envs[0].agents:
            for e in envs:
                e.reset()
        last = [e.last() for e in envs]
        same(list(last[0]), list(last[1]), f"last {t}")
        a = None if last[0][2] or last[0][3] else rng.uniform(-1.5, 1.5, 2)
        for e in envs:
            e.step(a)


@pytest.mark.parametrize("entry", ["EPISODE_PARAMETERS", "ACTION_STAGES", "SENSORS"])
def test_a_changed_scenario_declaration_runs_numpy(monkeypatch, entry):
    # The kernel implements the built-in scenario entries only: a changed tuple (a draw or
    # a stage that is another function, a sensor fewer) runs the numpy reference.
    import dataclasses

    from cotransport_env import compiled, task

    monkeypatch.setattr(compiled, "_warned", set())  # warned once per reason and process
    entries = getattr(task, entry)
    first = entries[0]
    if entry == "EPISODE_PARAMETERS":
        changed = (dataclasses.replace(first, draw=lambda c, u: first.draw(c, u)), *entries[1:])
    elif entry == "ACTION_STAGES":
        changed = (dataclasses.replace(first, apply=lambda s, v: first.apply(s, v)), *entries[1:])
    else:
        changed = entries[:1]
    monkeypatch.setattr(task, entry, changed)
    assert not task.is_builtin()
    with pytest.warns(compiled.BackendFallbackWarning, match="not the built-in"):
        assert CoTransportEnv(scenario="hard").sim.backend == "numpy"
    with pytest.raises(ValueError, match="declaration"):
        CoTransportEnv(scenario="hard", backend="numba")


def test_a_declaration_changed_after_construction_changes_neither_backend(monkeypatch):
    from cotransport_env import task

    envs = [CoTransportEnv(backend=b) for b in ("numpy", "numba")]
    bonus = task.RewardTerm("reward_bonus", "1", lambda c: np.ones(c.steps.shape))
    monkeypatch.setattr(task, "REWARD_TERMS", (*task.REWARD_TERMS, bonus))
    out = [e.reset(seed=0) for e in envs]
    out = [e.step(np.zeros(6)) for e in envs]
    same(list(out[0]), list(out[1]), "step")
    assert "reward_bonus" not in out[0][4]


@pytest.mark.parametrize("scenario", ["nominal", "hard"])
def test_a_pickled_numba_env_steps_in_a_fresh_process(tmp_path, scenario):
    import pickle
    import subprocess
    import sys

    # The scenario's hidden parameters and delay line travel with it.
    env = CoTransportEnv(backend="numba", dim=3, n_robots=4, scenario=scenario)
    env.reset(seed=8)
    env.step(np.full(12, 0.3))
    (tmp_path / "env.pkl").write_bytes(pickle.dumps(env))
    expected = env.step(np.full(12, -0.2))[0]
    code = (
        "import pickle, sys, numpy as np\n"
        f"env = pickle.loads(open({str(tmp_path / 'env.pkl')!r}, 'rb').read())\n"
        "assert env.sim.backend == 'numba'\n"
        "obs = env.step(np.full(12, -0.2))[0]\n"
        "env.reset(); env.step(np.zeros(12))\n"
        "sys.stdout.write(obs.tobytes().hex())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    np.testing.assert_array_equal(np.frombuffer(bytes.fromhex(out.stdout)), expected)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_pickled_scenario_env_steps_on_as_it_would_have(backend):
    # The sim keeps the scenario's active declaration entries (code) by their positions.
    import pickle

    env = CoTransportEnv(backend=backend, scenario="hard", failure_window=(0.0, 0.05))
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.uniform(-1, 1, 6))
    copy = pickle.loads(pickle.dumps(env))
    assert copy.sim.backend == backend
    for t in range(30):
        a = rng.uniform(-1, 1, 6)
        same(list(env.step(a)), list(copy.step(a)), f"step {t}")
