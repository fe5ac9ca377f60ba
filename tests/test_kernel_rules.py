"""The compiled kernels made from one source (cotransport_env/kernel_rules.py and
kernel_template.py.in): the generated file is current, every built-in rule of the declaration
has its kernel rule with the numpy rule's fingerprint, an edited rule is caught before a
kernel runs, a fallback to numpy says why, and a field and a term added to the built-in task
are one declaration entry plus one kernel rule each, on the compiled backend too."""

import dataclasses
import importlib.util
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from cotransport_env import _kernels, compiled, kernel_rules, task
from cotransport_env.commands import CircleCommand
from cotransport_env.config import TransportConfig
from cotransport_env.sim import STATE_ARRAYS, TransportSim


def test_the_generated_kernels_are_current():
    assert kernel_rules.GENERATED.read_text() == kernel_rules.render(), (
        "cotransport_env/_kernels.py is stale: run python -m cotransport_env.kernel_rules"
    )


def test_every_builtin_rule_has_a_kernel_rule_with_the_numpy_rules_fingerprint():
    decl = task.builtin()
    found = kernel_rules.pairs(decl)
    assert [e.name for e, _ in found["reward_terms"]] == [t.name for t in task.REWARD_TERMS]
    assert kernel_rules.stale_rules(decl) == []
    assert compiled.kernel_mismatch() is None
    recorded = {(kind, name) for kind, name, _ in _kernels.FINGERPRINTS}
    assert len(recorded) == sum(len(v) for v in found.values())
    # The layout the kernels write is the declaration's.
    assert _kernels.OBSERVATION == tuple((f.name, f.per_robot, f.option) for f in task.OBSERVATION)
    assert compiled.REWARD_TERMS == tuple(t.name for t in task.REWARD_TERMS)
    assert compiled.TERMINATION_REASONS == task.TERMINATION_REASONS
    assert _kernels.INFO_FIELDS == tuple(f.name for f in task.INFO_FIELDS)


def test_fingerprints_follow_the_formula_not_its_layout_or_documentation():
    term = task.REWARD_TERMS[0]
    same = dataclasses.replace(term, formula="another text")
    assert kernel_rules.fingerprint(same) == kernel_rules.fingerprint(term)
    edited = dataclasses.replace(term, value=lambda c: -2.0 * c.err_norm)
    assert kernel_rules.fingerprint(edited) != kernel_rules.fingerprint(term)
    # A module-level helper a rule calls counts too (the failure stage's task.failed_rows).
    stage = next(s for s in task.ACTION_STAGES if s.name == "failure")
    assert "failed_rows" in kernel_rules._source(stage.apply, set())
    decl = dataclasses.replace(task.builtin(), reward_terms=(edited, *task.REWARD_TERMS[1:]))
    assert [line.split(":")[0] for line in kernel_rules.stale_rules(decl)] == [
        "reward_terms 'reward_tracking'"
    ]
    with pytest.raises(ValueError, match="reward_tracking"):
        kernel_rules.render(decl)
    extra = task.RewardTerm("x", "", lambda c: None)
    missing = dataclasses.replace(decl, reward_terms=(*task.REWARD_TERMS, extra))
    with pytest.raises(ValueError, match=r"reward term 'x'.*no kernel rule"):
        kernel_rules.render(missing)


def _run(code, cwd, env_update):
    env = {k: v for k, v in os.environ.items() if k != compiled.DISABLE_ENV_VAR}
    env.update(env_update, PYTHONDONTWRITEBYTECODE="1")
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


def test_an_edited_builtin_rule_without_its_kernel_rule_runs_numpy_and_says_so(tmp_path):
    # task.py edited in a copy of the package: the tracking reward doubled, the kernels not
    # regenerated. The sim notices before any kernel runs, warns and runs numpy.
    package = tmp_path / "cotransport_env"
    shutil.copytree(
        Path(task.__file__).parent, package, ignore=shutil.ignore_patterns("__pycache__")
    )
    source = (package / "task.py").read_text()
    old = "lambda c: -c.err_norm)"
    assert source.count(old) == 1
    (package / "task.py").write_text(source.replace(old, "lambda c: -2.0 * c.err_norm)"))
    out = _run(
        """
        import warnings
        import numpy as np
        import cotransport_env
        from cotransport_env import CoTransportEnv, compiled
        assert cotransport_env.__file__.startswith(ROOT)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env = CoTransportEnv()
            CoTransportEnv()  # the same reason: warned once
        assert env.sim.backend == "numpy", env.sim.backend
        assert [w.category for w in caught] == [compiled.BackendFallbackWarning], caught
        print(caught[0].message)
        env.reset(seed=0)
        _, reward, *_, info = env.step(np.zeros(env.action_space.shape))
        assert info["reward_tracking"] == -2.0 * info["tracking_error"]
        """.replace("ROOT", repr(str(tmp_path))),
        tmp_path,
        {"PYTHONPATH": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "numba")},
    )
    assert "reward_terms 'reward_tracking'" in out and "kernel_rules" in out, out


def test_without_numba_the_sim_says_why_it_runs_numpy(tmp_path):
    out = _run(
        """
        import sys, warnings
        sys.modules["numba"] = None  # numba not installed
        from cotransport_env import BackendFallbackWarning, CoTransportEnv
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert CoTransportEnv().sim.backend == "numpy"
            assert CoTransportEnv(scenario="hard").sim.backend == "numpy"
        assert [w.category for w in caught] == [BackendFallbackWarning], caught
        print(caught[0].message)
        """,
        tmp_path,
        {"PYTHONPATH": str(Path(task.__file__).parents[1])},
    )
    assert "numba is not installed" in out, out


def test_the_kernels_layout_is_checked_against_the_declaration(monkeypatch):
    assert compiled._layout_mismatch() is None
    builtin = task.builtin()
    swapped = dataclasses.replace(builtin, reward_terms=builtin.reward_terms[::-1])
    monkeypatch.setattr(task, "_BUILTIN", swapped)
    assert "reward terms" in compiled._layout_mismatch()
    monkeypatch.setattr(task, "_BUILTIN", dataclasses.replace(builtin, sensors=builtin.sensors[:1]))
    assert "sensors" in compiled._layout_mismatch()
    monkeypatch.setattr(task, "_BUILTIN", builtin)
    monkeypatch.setattr(compiled, "_LAYOUT_MISMATCH", "the layout differs")
    with pytest.raises(ValueError, match="the layout differs"):
        TransportSim(TransportConfig(), backend="numba")


@pytest.fixture
def fresh_warnings(monkeypatch):
    monkeypatch.setattr(compiled, "_warned", set())


def test_a_fallback_to_numpy_warns_once_per_reason(fresh_warnings, monkeypatch):
    pytest.importorskip("numba")

    class MyCircle(CircleCommand):  # user code: not compiled
        pass

    cfg = TransportConfig(command=MyCircle())
    with pytest.warns(compiled.BackendFallbackWarning, match="MyCircle is not a built-in"):
        assert TransportSim(cfg).backend == "numpy"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert TransportSim(cfg).backend == "numpy"  # said once
        assert TransportSim(cfg, backend="numpy").backend == "numpy"  # asked for: silent
        assert TransportSim(TransportConfig()).backend == "numba"
    monkeypatch.setattr(task, "REWARD_TERMS", task.REWARD_TERMS[:-1])
    with pytest.warns(compiled.BackendFallbackWarning, match="declaration.*not the built-in"):
        assert TransportSim(TransportConfig()).backend == "numpy"
    monkeypatch.setenv(compiled.DISABLE_ENV_VAR, "1")
    monkeypatch.setattr(task, "REWARD_TERMS", task.builtin().reward_terms)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert TransportSim(TransportConfig()).backend == "numpy"  # disabled by the user
    with pytest.raises(ValueError, match="disabled"):
        TransportSim(TransportConfig(), backend="numba")


def test_a_field_and_a_term_added_to_the_builtin_task_run_compiled(
    tmp_path, monkeypatch, fresh_warnings
):
    """The recipe on the compiled backend: one entry in task.OBSERVATION and one kernel rule,
    one entry in task.REWARD_TERMS and one kernel rule; the kernels rendered from them match
    the numpy reference bitwise."""
    pytest.importorskip("numba")
    total = task.ObsField(
        "velocity_sum", False, "m/s", "``v_o + v_c``", "tracking_error",
        lambda s: s.object_vel + s.command_vel,
    )  # fmt: skip
    speed = task.RewardTerm("reward_speed", "``-0.25 |v_o|^2``", lambda c: -0.25 * c.speed2)
    rules = kernel_rules.RULES.replace(
        observation=(
            *kernel_rules.RULES.observation,
            kernel_rules.KernelRule(
                "velocity_sum", kernel_rules.fingerprint(total), "OBJECT_VEL(k) + COMMAND_VEL(k)"
            ),
        ),
        reward_terms=(
            *kernel_rules.RULES.reward_terms,
            kernel_rules.KernelRule(
                "reward_speed", kernel_rules.fingerprint(speed), "{r} = -0.25 * speed2"
            ),
        ),
    )
    monkeypatch.setattr(task, "OBSERVATION", (*task.OBSERVATION, total))
    monkeypatch.setattr(task, "REWARD_TERMS", (*task.REWARD_TERMS, speed))
    decl = task.current()
    path = tmp_path / "my_kernels.py"
    path.write_text(kernel_rules.render(decl, rules))
    spec = importlib.util.spec_from_file_location("my_kernels", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.REWARD_TERMS[-1] == "reward_speed"
    assert module.OBSERVATION[-1] == ("velocity_sum", False, None)
    kernels = compiled.compile_kernels(module)

    cfg = TransportConfig(command=CircleCommand(), action_penalty=0.1)
    b, n, d = 5, cfg.n_robots, cfg.dim
    with pytest.warns(compiled.BackendFallbackWarning):
        ref = TransportSim(cfg, batch_size=b)  # numpy: not the built-in declaration
    ref.reset_many(range(b), [np.random.default_rng(s) for s in range(b)])
    state = {name: getattr(ref, name).copy() for name in STATE_ARRAYS}
    kind, consts = compiled.command_spec(cfg.command, d)
    params = compiled.step_params(cfg)
    size = ref.layout.size
    assert size == n * d + 5 * d
    out = [np.zeros((b, size)), np.zeros(b), np.zeros((b, 5)), np.zeros(b), np.zeros((b, n))]
    out += [np.zeros(b, dtype=np.int8), np.zeros(b, dtype=bool), np.zeros(b, dtype=bool)]
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = rng.uniform(-1.2, 1.2, (b, n * d))
        res = ref.act(action)
        args = (*state.values(), action, params, kind, consts, *out)
        assert kernels.control_step(*args) == -1
        np.testing.assert_array_equal(out[0], res.observation)
        np.testing.assert_array_equal(out[1], res.reward)
        for k, name in enumerate(module.REWARD_TERMS):
            np.testing.assert_array_equal(out[2][:, k], res.terms[name])
        for name in STATE_ARRAYS:
            np.testing.assert_array_equal(state[name], getattr(ref, name))
    np.testing.assert_array_equal(
        out[0][:, ref.layout.velocity_sum], ref.object_vel + ref.command_vel
    )
