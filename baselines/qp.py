"""The allocation QP of the paper's equation (8), with two solvers behind one interface.

For contact directions ``L = [l_1 .. l_N]`` (``n x N``), contact gain ``k_f``, velocity gain
``k_v`` and regularisation ``eps > 0``, given the tracking error ``e = v_o - v_c`` and the
command derivative ``dv_c``:

    s* = argmin_{s >= 0}  eps |s|^2 + | k_f L s - b |^2,      b = k_v e - dv_c.

Expanded, the cost is ``s^T H s - 2 g^T s + |b|^2`` with ``H = k_f^2 L^T L + eps I`` (positive
definite, so ``s*`` is unique) and ``g = k_f L^T b``. Equivalently a non-negative least-squares
problem ``min_{s >= 0} |A s - y|^2`` with ``A = [k_f L; sqrt(eps) I]``, ``y = [b; 0]``.

Solvers (``solver=``):

- ``"piqp"``: piqp's dense interior-point solver, set up once and updated with the linear term
  only. Its default tolerances leave errors of about 1e-8 absolute while ``s*`` is of order
  1e-2 and some components are exactly 0, so all four tolerances (primal, dual, duality gap
  absolute and relative) are set to :data:`PIQP_TOLERANCE`. The status is checked on every
  solve. Even then the cost is flat (curvature ``eps``) along the null space of ``L`` when
  ``N > n``, where a duality gap ``delta`` leaves errors ``~ sqrt(delta / eps)``; the answer is
  therefore polished on piqp's active set (see :meth:`AllocationQP._polish`).
- ``"exact"``: active-set enumeration, vectorised over a batch. For every subset ``S`` of
  robots, the unconstrained minimiser on ``S`` is ``s_S = H_SS^{-1} g_S`` (zero elsewhere), and
  the minimiser over ``s >= 0`` equals ``s_{S*}`` for its support ``S*``: ``s*`` is the feasible
  candidate of lowest cost. All ``2^N`` candidates come from one matrix product, which makes
  the solver exact to round-off and fast for small ``N`` (:data:`EXACT_MAX_ROBOTS`).
"""

from __future__ import annotations

import numpy as np

from cotransport_env.config import check_positive
from cotransport_env.dynamics import min_over_axis1

__all__ = [
    "EXACT_FASTER_UP_TO",
    "EXACT_MAX_ROBOTS",
    "PIQP_TOLERANCE",
    "SOLVERS",
    "AllocationQP",
    "QPError",
    "SolverFailedError",
    "UnknownSolverError",
]

PIQP_TOLERANCE = 1e-12
EXACT_MAX_ROBOTS = 12
# Robots up to which the batched exact solver beats a loop of piqp solves (benchmarks/qp_solvers.py).
EXACT_FASTER_UP_TO = 8
_EXACT_CHUNK_ELEMENTS = 1 << 21
SOLVERS = ("piqp", "exact")


class QPError(Exception):
    """Base class of the allocation QP's errors."""


class UnknownSolverError(QPError, ValueError):
    """An unknown solver name was requested."""


class SolverFailedError(QPError, RuntimeError):
    """The numerical solver did not report success."""


class AllocationQP:
    """The allocation QP for fixed ``(L, k_f, k_v, eps)``; solve it for any ``(e, dv_c)``.

    Parameters
    ----------
    directions : (N, n) array, rows are the contact directions ``l_i``.
    contact_gain : ``k_f`` (> 0).
    velocity_gain : ``k_v`` (> 0).
    regularization : ``eps`` (> 0).
    solver : ``"piqp"`` or ``"exact"``.
    fallback : if ``True``, a failed piqp solve is answered by the exact solver and counted in
        :attr:`fallback_count`; otherwise it raises :class:`SolverFailedError`.

    Three robots 120 degrees apart, a command accelerating along +x at zero tracking error:
    the two robots behind the object (``l_2``, ``l_3`` point to -x) push, the front one does
    not, and both solvers agree.

    >>> L = [[1.0, 0.0], [-0.5, 0.866], [-0.5, -0.866]]
    >>> qp = AllocationQP(L, contact_gain=30.0, velocity_gain=0.5, regularization=0.01)
    >>> s = qp.solve([0.0, 0.0], [0.3, 0.0])
    >>> s.round(4).tolist()
    [0.0, 0.01, 0.01]
    >>> exact = AllocationQP(L, 30.0, 0.5, 0.01, solver="exact")
    >>> bool(np.allclose(s, exact.solve([0.0, 0.0], [0.3, 0.0]), rtol=0, atol=1e-12))
    True
    """

    def __init__(
        self,
        directions,
        contact_gain: float,
        velocity_gain: float,
        regularization: float,
        solver: str = "piqp",
        fallback: bool = False,
    ):
        d = np.array(directions, dtype=float)
        if d.ndim != 2 or d.shape[0] < 1 or not np.all(np.isfinite(d)):
            raise ValueError(f"directions must be a finite (N, n) array, got shape {d.shape}")
        contact_gain = check_positive("contact_gain", contact_gain)
        velocity_gain = check_positive("velocity_gain", velocity_gain)
        regularization = check_positive("regularization", regularization)
        if solver not in SOLVERS:
            raise UnknownSolverError(f"unknown solver {solver!r}; known solvers: {list(SOLVERS)}")
        if solver == "exact" and d.shape[0] > EXACT_MAX_ROBOTS:
            raise ValueError(
                f"the exact solver enumerates 2^N active sets and supports N <= "
                f"{EXACT_MAX_ROBOTS}, got N={d.shape[0]}; use solver='piqp'"
            )
        self.directions = d
        self.n_robots, self.dim = d.shape
        self.contact_gain = float(contact_gain)
        self.velocity_gain = float(velocity_gain)
        self.regularization = float(regularization)
        self.solver = solver
        self.fallback = bool(fallback)
        self.fallback_count = 0
        self.polish_failures = 0
        self.hessian = self.contact_gain**2 * d @ d.T + self.regularization * np.eye(self.n_robots)
        self._exact_tables = None
        self._inverse_by_mask = None
        self._piqp = None

    # ------------------------------------------------------------------ public
    def linear_term(self, tracking_error: np.ndarray, command_acc: np.ndarray) -> np.ndarray:
        """``g = k_f L^T (k_v e - dv_c)`` for a batch ``(B, n)``: shape ``(B, N)``."""
        b = self.velocity_gain * tracking_error - command_acc
        return (self.contact_gain * b) @ self.directions.T

    def solve(self, tracking_error, command_acc) -> np.ndarray:
        """``s*`` for one problem (``(n,)`` inputs, ``(N,)`` result) or a batch (``(B, n)``)."""
        e = np.asarray(tracking_error, dtype=float)
        dv = np.asarray(command_acc, dtype=float)
        single = e.ndim == 1
        e2, dv2 = np.atleast_2d(e), np.atleast_2d(dv)
        if e2.ndim != 2 or e2.shape != dv2.shape or e2.shape[1] != self.dim:
            raise ValueError(
                f"tracking_error and command_acc must both have shape (n,) or (B, n) with "
                f"n={self.dim}, got {e.shape} and {dv.shape}"
            )
        if not (np.isfinite(e2).all() and np.isfinite(dv2).all()):
            raise ValueError("tracking_error and command_acc must be finite")
        g = self.linear_term(e2, dv2)
        s = self._solve_exact(g) if self.solver == "exact" else self._solve_piqp(g)
        return s[0] if single else s

    def objective(self, s: np.ndarray, tracking_error, command_acc) -> np.ndarray:
        """The QP's cost ``eps |s|^2 + |k_f L s - b|^2`` (for checks and tests)."""
        b = self.velocity_gain * np.asarray(tracking_error) - np.asarray(command_acc)
        r = self.contact_gain * np.asarray(s) @ self.directions - b
        return self.regularization * (np.asarray(s) ** 2).sum(-1) + (r * r).sum(-1)

    # ------------------------------------------------------------------ exact
    def _tables(self):
        """Per-subset tables, built once: ``g @ cand_table`` gives every candidate ``s_S`` and
        ``g @ grad_table`` its gradient ``H s_S - g`` with the entries on ``S`` set to 0
        (they are 0 analytically)."""
        if self._exact_tables is None:
            n = self.n_robots
            count = 1 << n
            inv = np.zeros((count, n, n))  # inv[mask] embeds H_SS^{-1}, S = bits of mask
            support = np.zeros((count, n), dtype=bool)
            for mask in range(1, count):
                idx = np.flatnonzero([(mask >> i) & 1 for i in range(n)])
                support[mask, idx] = True
                inv[mask][np.ix_(idx, idx)] = np.linalg.inv(self.hessian[np.ix_(idx, idx)])
            grad = inv @ self.hessian - np.eye(n)  # (H_SS^-1 embedded) H - I, transposed
            grad[np.broadcast_to(support[:, None, :], grad.shape)] = 0.0
            self._inverse_by_mask = inv
            # Columns ordered (component i, subset k): reductions over i then run over the
            # middle axis of a (B, N, K) array, which numpy does fast (unlike a short last axis).
            self._exact_tables = (
                np.ascontiguousarray(inv.transpose(1, 2, 0).reshape(n, -1)),
                np.ascontiguousarray(grad.transpose(1, 2, 0).reshape(n, -1)),
                np.linalg.norm(self.hessian, 2),
            )
        return self._exact_tables

    def _solve_exact(self, g: np.ndarray) -> np.ndarray:
        cand_table, grad_table, hess_norm = self._tables()
        chunk = max(1, _EXACT_CHUNK_ELEMENTS // cand_table.shape[1])
        if g.shape[0] > chunk:  # bound the (B, N, 2^N) work arrays for large N
            return np.concatenate(
                [self._solve_exact(g[i : i + chunk]) for i in range(0, g.shape[0], chunk)]
            )
        bsz, n = g.shape
        cand = (g @ cand_table).reshape(bsz, n, -1)  # (B, N, K); H_SS^{-1} is symmetric
        grad = (g @ grad_table).reshape(bsz, n, -1)
        # KKT residual of each candidate: primal s_S >= 0, dual (H s - g)_j >= 0 off S (on S
        # it is 0). Exactly one candidate satisfies both up to round-off; two candidates can
        # tie in cost to 1e-16 (a component of order 1e-8), so the cost alone cannot pick it.
        viol = np.maximum(min_over_axis1(cand) * -hess_norm, -min_over_axis1(grad))
        best = np.argmin(viol, axis=1)
        return np.maximum(cand[np.arange(bsz), :, best], 0.0)

    # ------------------------------------------------------------------ piqp
    def _piqp_solver(self):
        if self._piqp is None:
            import piqp

            solver = piqp.DenseSolver()
            st = solver.settings
            st.eps_abs = st.eps_rel = PIQP_TOLERANCE
            st.eps_duality_gap_abs = st.eps_duality_gap_rel = PIQP_TOLERANCE
            st.check_duality_gap = True
            solver.setup(
                np.asfortranarray(2.0 * self.hessian),
                np.zeros(self.n_robots),
                x_l=np.zeros(self.n_robots),
            )
            self._piqp = (piqp, solver)
        return self._piqp

    def _solve_piqp(self, g: np.ndarray) -> np.ndarray:
        piqp, solver = self._piqp_solver()
        out = np.empty_like(g)
        for k in range(g.shape[0]):
            solver.update(c=-2.0 * g[k])
            status = solver.solve()
            if status != piqp.PIQP_SOLVED:
                if not self.fallback:
                    raise SolverFailedError(
                        f"piqp did not solve the allocation QP (status {status}); pass "
                        "fallback=True to answer with the exact solver instead"
                    )
                self.fallback_count += 1
                out[k] = self._solve_exact(g[k : k + 1])[0]
                continue
            out[k] = self._polish(solver.result.x, g[k])
        return out

    def _polish(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Solution polishing: re-solve on piqp's active set, refined until it is KKT.

        An interior-point method stops on the duality gap ``delta`` (1e-13 here). Along the
        directions where only ``eps`` curves the cost (the null space of ``L``, N > n), that
        leaves errors of order ``sqrt(delta / eps)``, about 1e-6 for N = 8 and eps = 0.01, so
        components that are 0 at the optimum can come out at 1e-6. piqp's support is nearly
        right, so a few primal-dual active-set corrections from it reach the exact KKT point:
        solve ``H_SS s_S = g_S``; drop the most negative ``s_j`` from ``S`` or add the most
        negative gradient ``(H s - g)_j`` outside ``S``; stop when neither exists. If that does
        not converge in ``2N`` corrections, piqp's own answer is returned and
        :attr:`polish_failures` counts it.
        """
        n = self.n_robots
        support = x > 1e-4 * max(float(x.max()), 1e-300)
        tol = 1e-11 * (float(np.abs(g).max()) + 1e-300)
        inverse = self._inverse_by_mask if n <= EXACT_MAX_ROBOTS else None
        if inverse is None and n <= EXACT_MAX_ROBOTS:
            self._tables()
            inverse = self._inverse_by_mask
        bits = 1 << np.arange(n)
        for _ in range(2 * n + 1):
            if inverse is not None:
                s = inverse[int(bits[support].sum())] @ g
            else:
                s = np.zeros(n)
                idx = np.flatnonzero(support)
                if idx.size:
                    s[idx] = np.linalg.solve(self.hessian[np.ix_(idx, idx)], g[idx])
            if s.min() < 0.0:
                support[np.argmin(s)] = False
                continue
            grad = self.hessian @ s - g
            grad[support] = 0.0
            j = int(np.argmin(grad))
            if grad[j] >= -tol:
                return s
            support[j] = True
        self.polish_failures += 1
        return np.maximum(x, 0.0)
