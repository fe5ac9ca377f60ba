"""Contact force (the paper's equation (3)) and the integrator, pure numpy, leading batch axis.

Shapes: ``B`` environments, ``N`` robots, ``n = dim``. Robot positions ``(B, N, n)``,
object position and velocity ``(B, n)``.

Model. Robots are single integrators, ``dp_i/dt = v_i``; the object is a double integrator
driven by one-sided springs,

    dv_o/dt = f = -k_f sum_i max(D + D_o - |p_i - p_o|, 0) (p_i - p_o) / |p_i - p_o|.

Singular case: when a robot centre coincides with the object centre (``p_i = p_o``) the
direction is undefined (the paper defines ``f`` only for ``p_i != p_o``). We set that robot's
contribution to zero, the average over all directions of the set-valued limit; the force stays
finite everywhere.

Integration over one control period ``dt`` with the robot velocities held (zero-order hold):
robot positions are exact, ``p_i(t + tau) = p_i(t) + v_i tau``. The object is integrated with
``n_substeps`` classical Runge-Kutta (RK4) steps, in the Runge-Kutta-Nystrom form for
second-order systems, with the robot positions evaluated exactly at each stage time. The
force is only Lipschitz (the ``max`` has a kink when contact begins or ends), so the observed
order drops from 4 toward 2 at contact events; ``tests/test_dynamics.py`` measures the error
against ``scipy.integrate.solve_ivp`` and its convergence as the substep shrinks.
"""

from __future__ import annotations

import numpy as np

__all__ = ["contact_acceleration", "min_over_axis1", "penetrations", "step_zoh"]


# Added to distances before dividing: a robot exactly at the object centre has p_i - p_o = 0,
# so its term coef * (p_i - p_o) is 0 for any finite coef (the convention of the docstring).
_TINY = 1e-300


def min_over_axis1(x: np.ndarray, maximum: bool = False) -> np.ndarray:
    """``x.min(axis=1)`` (or ``max``) for a short axis 1 (robots, components), as a chain of
    elementwise ``np.minimum`` calls: numpy's reduction over a short axis is 5-20x slower
    than that at large batch (measured at B = 1024, N = 3)."""
    op = np.maximum if maximum else np.minimum
    out = op(x[:, 0], x[:, 1]) if x.shape[1] > 1 else x[:, 0].copy()
    for i in range(2, x.shape[1]):
        op(out, x[:, i], out=out)
    return out


def penetrations(rel_pos: np.ndarray, contact_radius: float) -> np.ndarray:
    """Overlap depths ``max(D + D_o - |p_i - p_o|, 0)``, shape ``(B, N)``.

    ``rel_pos`` holds ``p_i - p_o`` with shape ``(B, N, n)``.
    """
    dist = np.sqrt(np.einsum("bnd,bnd->bn", rel_pos, rel_pos))
    return np.maximum(contact_radius - dist, 0.0)


def contact_acceleration(
    rel_pos: np.ndarray, contact_radius: float, contact_gain: float
) -> np.ndarray:
    """The object's acceleration ``f`` of equation (3), shape ``(B, n)``.

    ``rel_pos`` holds ``p_i - p_o``, shape ``(B, N, n)``. A robot exactly at the object centre
    contributes zero (see the module docstring).
    """
    return _acceleration_t(np.asarray(rel_pos).transpose(2, 1, 0), contact_radius, contact_gain).T


def _acceleration_t(q: np.ndarray, radius: float, gain: float) -> np.ndarray:
    """:func:`contact_acceleration` in batch-last layout: ``q`` is ``(n, N, B)``, returns ``(n, B)``.

    Reductions over the small robot and component axes are fast in numpy only when the batch
    axis is the contiguous one, so the integrator works in this layout (3x faster at B=1024).
    Numpy call overhead dominates at small batch, so this uses as few array operations as
    possible: ``max(R - d, 0) / d == max(R / d - 1, 0)``.
    """
    # In place after the first einsum: at small batch each avoided allocation is a large
    # share of the cost (about 35% at B = 1); the arithmetic is unchanged.
    coef = np.einsum("dnb,dnb->nb", q, q)
    np.sqrt(coef, out=coef)
    coef += _TINY
    np.divide(radius, coef, out=coef)
    coef -= 1.0
    np.maximum(coef, 0.0, out=coef)
    coef *= -gain
    return np.einsum("dnb,nb->db", q, coef)


def step_zoh(
    robot_pos: np.ndarray,
    object_pos: np.ndarray,
    object_vel: np.ndarray,
    robot_vel: np.ndarray,
    dt: float,
    n_substeps: int,
    contact_radius: float,
    contact_gain: float | np.ndarray,
    drag: float = 0.0,
    force: tuple | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance the state by ``dt`` with ``robot_vel`` held; return new arrays.

    Shapes as in the module docstring; returns ``(robot_pos, object_pos, object_vel)`` after
    ``dt``. Inputs are not modified. Works internally in relative coordinates
    ``q_i = p_i - p_o``, whose rate is ``v_i - v_o``, in batch-last layout.

    ``contact_gain`` may be one value or one per copy ``(B,)``. The scenarios' disturbances
    add ``-drag v_o + F(t)`` to the object's acceleration, with ``force = (amplitude (B, n),
    phase (B, n), omega, t0 (B,))`` giving ``F_k(t0 + tau) = amplitude_k sin(omega (t0 +
    tau) + phase_k)``; the acceleration then depends on the velocity and the time, and the
    step is classical RK4 on ``(q, v)`` (:func:`_step_rk4`) instead of its Nystrom form.
    """
    if drag != 0.0 or force is not None:
        return _step_rk4(robot_pos, object_pos, object_vel, robot_vel, dt, n_substeps,
                         contact_radius, contact_gain, drag, force)  # fmt: skip
    h = dt / n_substeps
    half = 0.5 * h
    c3, c4, cp, cv = half * half, half * h, h * h / 6.0, h / 6.0
    radius, gain = contact_radius, contact_gain
    p = object_pos.T.copy()  # (n, B)
    v = object_vel.T.copy()
    vel = np.ascontiguousarray(np.transpose(robot_vel, (2, 1, 0)))  # (n, N, B)
    q = np.ascontiguousarray(np.transpose(robot_pos, (2, 1, 0))) - p[:, None, :]
    for _ in range(n_substeps):
        # RK4 in Runge-Kutta-Nystrom form; robot positions are exact at every stage time.
        # Written with in-place updates (same operations in the same order as the textbook
        # form q_mid = q + w h/2, q_end = q + w h, ...), which matters at small batch.
        w = vel - v[:, None, :]
        q_mid = w * half
        q_mid += q
        np.multiply(w, h, out=w)
        w += q
        q_end = w
        a1 = _acceleration_t(q, radius, gain)
        a2 = _acceleration_t(q_mid, radius, gain)
        q_mid -= (a1 * c3)[:, None, :]
        a3 = _acceleration_t(q_mid, radius, gain)
        a4 = _acceleration_t(q_end - (a2 * c4)[:, None, :], radius, gain)
        dp = a1 + a2
        dp += a3
        dp *= cp
        p += v * h
        p += dp
        a1 += a4
        a2 += a3
        a2 *= 2.0
        a1 += a2
        a1 *= cv
        v += a1
        q_end -= dp[:, None, :]
        q = q_end
    return robot_pos + robot_vel * dt, p.T, v.T


def _step_rk4(robot_pos, object_pos, object_vel, robot_vel, dt, n_substeps, radius, gain,
              drag, force):  # fmt: skip
    """:func:`step_zoh` with ``dv_o/dt = f(q) - drag v_o + F(t)``: classical RK4 on the
    first-order system ``(p_o, v_o)``, robot positions exact at every stage time (with
    ``drag = 0`` and no force it is the same method as the Nystrom form, to round-off:
    ``tests/test_scenarios.py``)."""
    h = dt / n_substeps
    half = 0.5 * h
    p = object_pos.T.copy()  # (n, B)
    v = object_vel.T.copy()
    vel = np.ascontiguousarray(np.transpose(robot_vel, (2, 1, 0)))  # (n, N, B)
    q = np.ascontiguousarray(np.transpose(robot_pos, (2, 1, 0))) - p[:, None, :]
    if force is not None:
        amplitude, phase, omega, t0 = force
        amplitude, phase = amplitude.T, phase.T  # (n, B)

    def accel(q_s, v_s, tau):
        a = _acceleration_t(q_s, radius, gain)
        if drag:
            a -= drag * v_s
        if force is not None:
            a += amplitude * np.sin(omega * (t0 + tau) + phase)
        return a

    for k in range(n_substeps):
        tau = k * h
        a1 = accel(q, v, tau)
        v2 = v + half * a1
        a2 = accel(q + half * (vel - v[:, None, :]), v2, tau + half)
        v3 = v + half * a2
        a3 = accel(q + half * (vel - v2[:, None, :]), v3, tau + half)
        v4 = v + h * a3
        a4 = accel(q + h * (vel - v3[:, None, :]), v4, tau + h)
        dp = (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        p = p + dp
        q = q + h * vel - dp[:, None, :]
    return robot_pos + robot_vel * dt, p.T, v.T
