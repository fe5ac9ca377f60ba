"""Contact directions ``l_i`` (the paper's Theorem 1): defaults and the theorem's checks.

The controller pushes the object with robot ``i`` along the constant unit direction ``-l_i``
(robot ``i`` sits at ``p_o + l_i (D + D_o - s_i)``). Theorem 1 asks of ``l_1 .. l_N``:

1. unit norm, ``|l_i| = 1``;
2. positive spanning of ``R^n``: ``max_i l^T l_i > 0`` for every unit ``l``;
3. any ``n`` of them linearly independent.

Under these the allocation QP always has a unique solution and any force can be produced.
"""

from __future__ import annotations

import itertools

import numpy as np

__all__ = ["check_contact_directions", "default_contact_directions"]

_UNIT_TOL = 1e-9
_INDEPENDENCE_TOL = 1e-9
_SPAN_TOL = 1e-9


def default_contact_directions(n_robots: int, dim: int) -> np.ndarray:
    """Return ``(n_robots, dim)`` unit directions that satisfy Theorem 1.

    - ``dim=1``: alternating ``+1, -1, +1, ...``.
    - ``dim=2``: odd ``N``: evenly spaced on the circle, ``l_i = [cos 2pi i/N, sin 2pi i/N]``
      (``i = 0 .. N-1``), which is the paper's choice for ``N=3``. Even ``N``: evenly spaced
      directions contain antipodal (hence linearly dependent) pairs, so the second half of
      the circle is rotated by half a spacing: ``theta_i = 2pi i/N`` for ``i < N/2`` and
      ``pi + pi/N + 2pi (i - N/2)/N`` after. No two are collinear, the largest gap is
      ``3pi/N < pi``.
    - ``dim=3``: ``N=4`` a regular tetrahedron; otherwise a Fibonacci lattice on the sphere,
      well spread. Its symmetric form (offset 1/2) has coplanar triples for odd ``N``, so the
      first offset in ``0.5, 0.4, 0.3, ...`` that passes Theorem 1's checks is used.

    The result is checked with :func:`check_contact_directions`.
    """
    if dim not in (1, 2, 3):
        raise ValueError(f"dim must be 1, 2 or 3, got {dim!r}")
    if n_robots < dim + 1:
        raise ValueError(
            f"n_robots must be at least dim + 1 = {dim + 1} to positively span R^{dim}, "
            f"got {n_robots}"
        )
    if dim == 1:
        dirs = np.where(np.arange(n_robots) % 2 == 0, 1.0, -1.0)[:, None]
    elif dim == 2:
        i = np.arange(n_robots)
        if n_robots % 2 == 1:
            theta = 2.0 * np.pi * i / n_robots
        else:
            half = n_robots // 2
            theta = np.where(
                i < half,
                2.0 * np.pi * i / n_robots,
                np.pi + np.pi / n_robots + 2.0 * np.pi * (i - half) / n_robots,
            )
        dirs = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    elif n_robots == 4:
        dirs = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(3)
    else:
        for offset in (0.5, 0.4, 0.3, 0.2, 0.6, 0.7, 0.8):
            dirs = _fibonacci_sphere(n_robots, offset)
            try:
                check_contact_directions(dirs)
                return dirs
            except ValueError:
                continue
    check_contact_directions(dirs)
    return dirs


def _fibonacci_sphere(n: int, offset: float) -> np.ndarray:
    i = np.arange(n) + offset
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def check_contact_directions(directions: np.ndarray) -> None:
    """Raise ``ValueError`` naming the failed condition of Theorem 1 and the vectors involved."""
    l_mat = np.asarray(directions, dtype=float)
    if l_mat.ndim != 2:
        raise ValueError(
            f"contact_directions must be an (n_robots, dim) array, got shape {l_mat.shape}"
        )
    n_vec, dim = l_mat.shape
    if not np.all(np.isfinite(l_mat)):
        raise ValueError("contact_directions must be finite")
    norms = np.linalg.norm(l_mat, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > _UNIT_TOL)
    if bad.size:
        raise ValueError(
            "contact_directions violate Theorem 1 (unit norm |l_i| = 1): "
            + ", ".join(f"l_{i} has norm {norms[i]:.6g}" for i in bad[:5])
        )
    if n_vec < dim + 1:
        raise ValueError(
            f"contact_directions violate Theorem 1 (positive spanning): {n_vec} vectors "
            f"cannot positively span R^{dim}, at least {dim + 1} are needed"
        )
    # Any `dim` of them linearly independent: every dim x dim minor is non-singular.
    combos = np.array(list(itertools.combinations(range(n_vec), dim)))
    dets = np.linalg.det(l_mat[combos])
    bad = np.flatnonzero(np.abs(dets) <= _INDEPENDENCE_TOL)
    if bad.size:
        names = ", ".join("(" + ", ".join(f"l_{j}" for j in combos[k]) + ")" for k in bad[:5])
        raise ValueError(
            "contact_directions violate Theorem 1 (any "
            f"{dim} linearly independent): linearly dependent sets {names}"
        )
    witness = _hemisphere_witness(l_mat)
    if witness is not None:
        raise ValueError(
            "contact_directions violate Theorem 1 (positive spanning): every l_i has "
            f"l^T l_i <= 0 for l = {np.array2string(witness, precision=4)}"
        )


def _hemisphere_witness(l_mat: np.ndarray) -> np.ndarray | None:
    """Return a unit ``l`` with ``max_i l^T l_i <= 0`` if one exists, else ``None``.

    The set ``{l : L^T l <= 0}`` is a polyhedral cone. ``L`` has full rank here, so the cone
    is pointed and, if it is not ``{0}``, has an extreme ray on which ``dim - 1`` linearly
    independent constraints are active: ``l`` is orthogonal to ``dim - 1`` of the ``l_i``.
    Enumerating those candidates (both signs) decides positive spanning exactly.
    """
    n_vec, dim = l_mat.shape
    if dim == 1:
        candidates = np.array([[1.0], [-1.0]])
    else:
        combos = list(itertools.combinations(range(n_vec), dim - 1))
        cands = []
        for combo in combos:
            sub = l_mat[list(combo)]
            _, _, vt = np.linalg.svd(sub)
            cands.append(vt[-1])
        cands = np.array(cands)
        candidates = np.concatenate([cands, -cands])
    worst = (candidates @ l_mat.T).max(axis=1)
    k = int(np.argmin(worst))
    if worst[k] <= _SPAN_TOL:
        return candidates[k]
    return None
