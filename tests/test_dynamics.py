"""Physics: force law, zero-order hold, RK4 accuracy against scipy, energy conservation."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cotransport_env.dynamics import contact_acceleration, penetrations, step_zoh
from cotransport_env.geometry import default_contact_directions

R, KF = 0.8, 30.0  # D + D_o and k_f of the paper


def test_single_contact_force_magnitude_and_direction():
    u = np.array([0.6, 0.8])
    d = 0.75  # overlap 0.05
    rel = (d * u)[None, None, :]
    acc = contact_acceleration(rel, R, KF)
    np.testing.assert_allclose(acc[0], -KF * (R - d) * u, rtol=1e-14)
    np.testing.assert_allclose(penetrations(rel, R), [[R - d]], rtol=1e-14)


def test_no_force_without_overlap_and_at_exact_touch():
    rel = np.array([[[0.8, 0.0], [0.0, -1.3], [-0.9, 0.1]]])
    np.testing.assert_array_equal(contact_acceleration(rel, R, KF), np.zeros((1, 2)))
    np.testing.assert_array_equal(penetrations(rel, R), np.zeros((1, 3)))


def test_forces_superpose_over_robots_and_batch():
    rng = np.random.default_rng(0)
    rel = rng.uniform(-1, 1, size=(5, 4, 3))
    total = contact_acceleration(rel, R, KF)
    parts = sum(contact_acceleration(rel[:, i : i + 1], R, KF) for i in range(4))
    np.testing.assert_allclose(total, parts, rtol=1e-12, atol=1e-15)
    for b in range(5):  # batch rows are independent
        np.testing.assert_allclose(contact_acceleration(rel[b : b + 1], R, KF)[0], total[b])


def test_singular_case_robot_at_object_centre_is_finite_and_zero():
    rel = np.array([[[0.0, 0.0], [0.7, 0.0]]])
    acc = contact_acceleration(rel, R, KF)
    assert np.all(np.isfinite(acc))
    np.testing.assert_allclose(acc[0], [-KF * 0.1, 0.0], rtol=1e-12)
    np.testing.assert_allclose(penetrations(rel, R)[0], [R, 0.1 + 0.0], rtol=1e-12)


def test_zero_order_hold_robot_positions_are_exact():
    rng = np.random.default_rng(1)
    rp = rng.normal(size=(3, 4, 2))
    rv = rng.normal(size=(3, 4, 2))
    po, vo = rng.normal(size=(3, 2)), rng.normal(size=(3, 2))
    new_rp, _, _ = step_zoh(rp, po, vo, rv, 0.05, 3, R, KF)
    np.testing.assert_array_equal(new_rp, rp + rv * 0.05)


def test_free_flight_is_exact():
    rp = np.array([[[5.0, 0.0], [-5.0, 0.0], [0.0, 5.0]]])
    po, vo = np.zeros((1, 2)), np.array([[0.3, -0.2]])
    _, p, v = step_zoh(rp, po, vo, np.zeros_like(rp), 0.1, 2, R, KF)
    np.testing.assert_allclose(p, po + 0.1 * vo, rtol=1e-15)
    np.testing.assert_array_equal(v, vo)


def _held_inputs(steps=400):
    """Held robot velocities from a formation-keeping pusher on the circle command: robots
    start slightly off formation, push, lose and regain contact (a contact-rich case)."""
    dirs = default_contact_directions(3, 2)
    rp = (dirs * (R + np.array([0.05, -0.03, 0.08])[:, None]))[None]
    po, vo = np.zeros((1, 2)), np.array([[0.2, 0.0]])
    vels = []
    r, p, v = rp, po, vo
    for k in range(steps):
        t = 0.05 * k
        vc = np.array([np.cos(t / 3), np.sin(t / 3)])
        target = p[:, None, :] + dirs[None] * (R - 0.03)
        vk = 2.0 * (target - r) + vc
        vels.append(vk)
        r, p, v = step_zoh(r, p, v, vk, 0.05, 16, R, KF)
    return rp, po, vo, np.array(vels)


def _reference(rp, po, vo, vels, dt):
    """scipy DOP853 at rtol 1e-12 on the same held inputs, one solve per control period."""
    out = []
    r, p, v = rp[0].copy(), po[0].copy(), vo[0].copy()
    dim = p.size
    for vk in vels[:, 0]:

        def rhs(t, y, r=r, vk=vk):
            a = contact_acceleration((r + vk * t - y[:dim])[None], R, KF)[0]
            return np.concatenate([y[dim:], a])

        sol = solve_ivp(rhs, (0.0, dt), np.concatenate([p, v]), "DOP853", rtol=1e-12, atol=1e-13)
        p, v = sol.y[:dim, -1], sol.y[dim:, -1]
        r = r + vk * dt
        out.append(np.concatenate([p, v]))
    return np.array(out)


def _ours(rp, po, vo, vels, dt, n_sub):
    out = []
    for vk in vels:
        rp, po, vo = step_zoh(rp, po, vo, vk, dt, n_sub, R, KF)
        out.append(np.concatenate([po[0], vo[0]]))
    return np.array(out)


def test_matches_independent_reference_and_converges():
    rp, po, vo, vels = _held_inputs()
    dt = 0.05
    ref = _reference(rp, po, vo, vels, dt)
    # Contacts open and close along the way (otherwise the test would be trivial).
    robots = rp[0] + np.cumsum(vels[:, 0], axis=0) * dt
    touching = penetrations(robots - ref[:, None, :2], R) > 0
    assert np.count_nonzero(np.diff(touching, axis=0)) >= 3
    assert np.ptp(ref[:, 2]) > 0.5
    errors = {n: np.abs(_ours(rp, po, vo, vels, dt, n) - ref).max() for n in (1, 2, 4, 8, 16, 32)}
    # Stated tolerance at the default substep (2 per control step, 0.025 s) over 20 s:
    # positions (m) and velocities (m/s) within 1e-3 of the reference.
    assert errors[2] < 1e-3
    assert errors[32] < 5e-5
    # Convergence: 32x finer substeps shrink the error at least 30x; the force's kink at
    # contact changes limits the order below RK4's 4 (see dynamics.py).
    assert errors[32] < errors[1] / 30


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_energy_conserved_with_robots_at_rest(dim):
    """With v_i = 0 the object moves in the potential U = k_f/2 sum pen_i^2 (f = -grad U),
    caged by robots that positively span R^dim: E = |v_o|^2/2 + U is conserved, and RK4's
    drift vanishes as the substep shrinks."""
    n = dim + 2
    rp = default_contact_directions(n, dim)[None] * 0.7  # all overlapping by 0.1
    rng = np.random.default_rng(dim)
    po, vo = np.zeros((1, dim)), rng.normal(scale=0.3, size=(1, dim))

    def energy(p, v):
        pen = penetrations(rp - p[:, None, :], R)
        return 0.5 * (v * v).sum() + 0.5 * KF * (pen * pen).sum()

    e0 = energy(po, vo)
    drift = {}
    for sub in (1, 16):
        p, v = po, vo
        for _ in range(400):  # 10 s
            _, p, v = step_zoh(rp, p, v, np.zeros_like(rp), 0.025, sub, R, KF)
        drift[sub] = abs(energy(p, v) - e0) / e0
    assert drift[16] < 1e-5
    assert drift[16] < drift[1] / 50


@pytest.mark.parametrize("shape", [(5, 1), (4, 3), (2, 8, 7)])
def test_min_over_axis1_equals_numpy(shape):
    from cotransport_env.dynamics import min_over_axis1

    x = np.random.default_rng(0).normal(size=shape)
    np.testing.assert_array_equal(min_over_axis1(x), x.min(axis=1))
    np.testing.assert_array_equal(min_over_axis1(x, maximum=True), x.max(axis=1))
    before = x.copy()
    min_over_axis1(x)
    np.testing.assert_array_equal(x, before)  # the input is not modified
