"""The allocation QP: piqp against the exact solver, scipy's NNLS and the KKT conditions."""

import numpy as np
import pytest
from scipy.optimize import nnls

from baselines.qp import AllocationQP, SolverFailedError, UnknownSolverError
from cotransport_env.geometry import default_contact_directions

CASES = [(3, 2), (4, 2), (8, 2), (4, 3), (8, 3)]


def _problems(dim, count, seed):
    rng = np.random.default_rng(seed)
    e = rng.normal(scale=0.5, size=(count, dim))
    dv = rng.normal(scale=0.3, size=(count, dim))
    return e, dv


def _kkt_residual(qp, s, e, dv):
    """Largest violation of s >= 0, (H s - g) >= 0 and complementarity, relative to |g|."""
    g = qp.linear_term(np.atleast_2d(e), np.atleast_2d(dv))
    grad = np.atleast_2d(s) @ qp.hessian - g
    scale = np.abs(g).max(axis=1, keepdims=True) + 1e-300
    s2 = np.atleast_2d(s)
    viol = np.maximum.reduce([-s2 * qp.hessian.max(), -grad, np.abs(s2 * grad) * 1e2])
    return (viol / scale).max()


@pytest.mark.parametrize(("n", "dim"), CASES)
def test_piqp_and_exact_agree_and_satisfy_kkt(n, dim):
    dirs = default_contact_directions(n, dim)
    e, dv = _problems(dim, 300, seed=n * 10 + dim)
    exact = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="exact")
    piqp = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="piqp")
    se, sp = exact.solve(e, dv), piqp.solve(e, dv)
    assert np.abs(se - sp).max() < 1e-8
    assert piqp.polish_failures == 0 and piqp.fallback_count == 0
    assert _kkt_residual(exact, se, e, dv) < 1e-9
    assert _kkt_residual(piqp, sp, e, dv) < 1e-9
    # Non-trivial instances: many have some but not all robots pushing.
    active = (se > 0).sum(axis=1)
    assert (active > 0).all() and (active < n).any()


@pytest.mark.parametrize(("n", "dim"), CASES)
def test_exact_matches_scipy_nnls(n, dim):
    dirs = default_contact_directions(n, dim)
    eps, kf, kv = 0.01, 30.0, 0.5
    e, dv = _problems(dim, 100, seed=1)
    ours = AllocationQP(dirs, kf, kv, eps, solver="exact").solve(e, dv)
    a = np.vstack([kf * dirs.T, np.sqrt(eps) * np.eye(n)])
    for k in range(e.shape[0]):
        ref, _ = nnls(a, np.concatenate([kv * e[k] - dv[k], np.zeros(n)]))
        np.testing.assert_allclose(ours[k], ref, atol=1e-10)


def test_batched_exact_equals_per_problem_and_objective_is_minimal():
    dirs = default_contact_directions(5, 3)
    qp = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="exact")
    e, dv = _problems(3, 64, seed=2)
    batch = qp.solve(e, dv)
    for k in range(64):
        np.testing.assert_allclose(batch[k], qp.solve(e[k], dv[k]), rtol=0, atol=1e-12)
    # No feasible perturbation lowers the cost.
    rng = np.random.default_rng(0)
    for k in range(8):
        best = qp.objective(batch[k], e[k], dv[k])
        trial = np.maximum(batch[k] + rng.normal(scale=1e-4, size=(200, 5)), 0)
        assert (qp.objective(trial, e[k], dv[k]) >= best - 1e-15).all()


def test_ideal_force_is_met_when_no_constraint_binds():
    """With eps -> small, k_f L s* equals b = k_v e - dv_c (positive spanning: always
    reachable), up to the relative bias eps / (k_f^2 lambda)."""
    dirs = default_contact_directions(3, 2)
    qp = AllocationQP(dirs, 30.0, 0.5, 1e-6, solver="exact")
    e, dv = _problems(2, 50, seed=3)
    s = qp.solve(e, dv)
    np.testing.assert_allclose(30.0 * s @ dirs, 0.5 * e - dv, rtol=1e-6, atol=1e-9)


def test_unknown_solver_lists_known_ones():
    with pytest.raises(UnknownSolverError, match=r"known solvers: \['piqp', 'exact'\]"):
        AllocationQP(default_contact_directions(3, 2), 30.0, 0.5, 0.01, solver="osqp")
    with pytest.raises(ValueError, match="known solvers"):  # UnknownSolverError is a ValueError
        AllocationQP(default_contact_directions(3, 2), 30.0, 0.5, 0.01, solver="osqp")


def test_solver_failure_raises_or_falls_back_and_counts():
    dirs = default_contact_directions(3, 2)
    e, dv = _problems(2, 5, seed=4)
    qp = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="piqp")
    qp._piqp_solver()[1].settings.max_iter = 1  # force piqp to stop unsolved
    with pytest.raises(SolverFailedError, match="fallback=True"):
        qp.solve(e, dv)
    qp2 = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="piqp", fallback=True)
    qp2._piqp_solver()[1].settings.max_iter = 1
    s = qp2.solve(e, dv)
    assert qp2.fallback_count == 5
    ref = AllocationQP(dirs, 30.0, 0.5, 0.01, solver="exact").solve(e, dv)
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"contact_gain": 0.0}, "contact_gain"),
        ({"velocity_gain": -1.0}, "velocity_gain"),
        ({"regularization": float("nan")}, "regularization"),
    ],
)
def test_bad_parameters(kwargs, match):
    base = {"contact_gain": 30.0, "velocity_gain": 0.5, "regularization": 0.01}
    with pytest.raises(ValueError, match=match):
        AllocationQP(default_contact_directions(3, 2), **{**base, **kwargs})


def test_bad_input_values_and_types():
    dirs = default_contact_directions(3, 2)
    with pytest.raises(TypeError, match="velocity_gain"):
        AllocationQP(dirs, 30.0, "fast", 0.01)
    with pytest.raises(TypeError, match="contact_gain"):
        AllocationQP(dirs, True, 0.5, 0.01)
    qp = AllocationQP(dirs, 30.0, 0.5, 0.01)
    with pytest.raises(ValueError, match="finite"):
        qp.solve([np.nan, 0.0], [0.0, 0.0])


def test_bad_input_shapes():
    qp = AllocationQP(default_contact_directions(3, 2), 30.0, 0.5, 0.01)
    with pytest.raises(ValueError, match="shape"):
        qp.solve(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        qp.solve(np.zeros((4, 2)), np.zeros((3, 2)))


def test_exact_solver_refuses_large_n():
    with pytest.raises(ValueError, match="piqp"):
        AllocationQP(default_contact_directions(13, 2), 30.0, 0.5, 0.01, solver="exact")
