"""Checks of what users pass to every env (one implementation, used by all of them).

Bad input raises ``TypeError`` (wrong kind of value) or ``ValueError`` (right kind, bad
value) naming what is wrong and what was expected, before any state changes.
"""

from __future__ import annotations

import numpy as np

from cotransport_env.rendering import RENDER_MODES

__all__ = ["as_action", "check_render_mode", "is_int", "validate_action"]


def is_int(x) -> bool:
    """A Python or numpy integer, and not a bool."""
    return isinstance(x, int | np.integer) and not isinstance(x, bool | np.bool_)


def check_render_mode(render_mode, modes=RENDER_MODES) -> str | None:
    """``render_mode`` if it is ``None`` or one of ``modes``; ``ValueError`` otherwise."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be one of {list(modes)} or None, got {render_mode!r}")
    return render_mode


def as_action(action, shape: tuple[int, ...], what: str = "action") -> np.ndarray:
    """``action`` as a float64 array of ``shape`` (not clipped, finiteness not checked):
    ``TypeError`` if it is not numeric, ``ValueError`` for another shape."""
    try:
        arr = np.asarray(action, dtype=np.float64, order="C")
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} must be numeric with shape {shape}, got {action!r}") from exc
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
    if not arr.flags.writeable:
        # A read-only array would make numba compile the kernel again (another array type).
        arr = arr.copy()
    return arr


def validate_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """``action`` as a float array of ``shape`` clipped to [-1, 1]; as :func:`as_action`, and
    ``ValueError`` for a NaN or inf entry.

    >>> validate_action([0.5, 2.0], (2,))
    array([0.5, 1. ])
    """
    arr = as_action(action, shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"action must be finite, got {arr}")
    return np.clip(arr, -1.0, 1.0)
