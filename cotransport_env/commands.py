"""Velocity-command signals ``v_c(t)`` with analytic ``dv_c`` and ``ddv_c``, batched.

Every signal satisfies the paper's Assumption 1: smooth, with ``|v_c| <= speed_bound``,
``|dv_c| <= accel_bound`` and ``|ddv_c| <= jerk_bound`` for all ``t >= 0``
(:meth:`VelocityCommand.bounds`). A signal is a *family*: :meth:`VelocityCommand.sample`
draws one member's parameters (a flat float vector) from the environment's RNG at reset, and
:meth:`VelocityCommand.evaluate` evaluates a batch of members, one parameter row per
environment. Deterministic signals (``"paper"``) have zero parameters.

To use your own signal, subclass :class:`VelocityCommand` and pass an instance as
``command=`` to the environment: implement ``param_size``, ``evaluate`` (vectorised over the
batch axis), ``bounds`` and either ``sample(rng, dim)`` or, for fast batched resets,
``n_uniforms(dim)`` and ``from_uniforms(u, dim)``.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "COMMANDS",
    "CircleCommand",
    "CommandBounds",
    "ConstantCommand",
    "LissajousCommand",
    "PaperCommand",
    "RandomSmoothCommand",
    "VelocityCommand",
    "make_command",
]


@dataclass(frozen=True)
class CommandBounds:
    """Assumption 1's constants: bounds on ``|v_c|``, ``|dv_c|`` and ``|ddv_c|``."""

    speed: float
    accel: float
    jerk: float


def _check_range(name: str, value) -> tuple[float, float]:
    """Accept a positive number or a ``(low, high)`` pair with ``0 < low <= high``."""
    try:
        if np.isscalar(value):
            lo = hi = float(value)
        else:
            pair = tuple(value)
            if len(pair) != 2:
                raise ValueError
            lo, hi = float(pair[0]), float(pair[1])
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a number or a (low, high) pair of numbers, got {value!r}"
        ) from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo <= hi):
        raise ValueError(f"{name} must satisfy 0 < low <= high < inf, got {value!r}")
    return lo, hi


def normals_from_uniforms(u: np.ndarray) -> np.ndarray:
    """Standard normals from pairs of ``U[0, 1)`` numbers (Box-Muller), same shape as ``u``;
    the last axis must have even length."""
    u1, u2 = u[..., 0::2], u[..., 1::2]
    r = np.sqrt(-2.0 * np.log1p(-u1))  # 1 - u1 lies in (0, 1]
    out = np.empty_like(u)
    out[..., 0::2] = r * np.cos(2.0 * np.pi * u2)
    out[..., 1::2] = r * np.sin(2.0 * np.pi * u2)
    return out


def _even(k: int) -> int:
    return k + (k % 2)


def _unit_rows(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Rows of ``x`` normalised; rows of (almost) zero norm, probability ~0, get ``fallback``."""
    norm = np.sqrt(np.einsum("md,md->m", x, x))[:, None]
    ok = norm > 1e-9
    return np.where(ok, x / np.where(ok, norm, 1.0), fallback)


def _planes(u: np.ndarray, dim: int) -> np.ndarray:
    """Orthonormal ``u, w`` (concatenated, ``(m, 2 dim)``) spanning each row's signal plane.

    1D: ``u = [1], w = [0]``. 2D: the plane is fixed (a random phase and sense already cover
    every orientation). 3D: a random plane, Gram-Schmidt on two Gaussian vectors made from
    the 6 uniforms of each row (see :func:`_plane_uniforms`).
    """
    m = u.shape[0]
    if dim == 1:
        return np.tile([1.0, 0.0], (m, 1))
    if dim == 2:
        return np.tile([1.0, 0.0, 0.0, 1.0], (m, 1))
    g = normals_from_uniforms(u)
    a = _unit_rows(g[:, :3], np.array([1.0, 0.0, 0.0]))
    b = g[:, 3:] - np.einsum("md,md->m", g[:, 3:], a)[:, None] * a
    # A fallback orthogonal to a: a x e_z (or a x e_x when a is along e_z).
    alt = np.cross(a, np.where(np.abs(a[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]]))
    alt /= np.linalg.norm(alt, axis=1, keepdims=True)
    return np.concatenate([a, _unit_rows(b, alt)], axis=1)


def _plane_uniforms(dim: int) -> int:
    return 6 if dim == 3 else 0


def _lerp(lo_hi: tuple[float, float], u: np.ndarray) -> np.ndarray:
    return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * u


class VelocityCommand(abc.ABC):
    """A family of smooth velocity commands, evaluated in batch.

    Subclasses implement :meth:`param_size`, :meth:`sample`, :meth:`evaluate` and
    :meth:`bounds`. ``evaluate(t, params, dim)`` takes ``t`` of shape ``(B,)`` and
    ``params`` of shape ``(B, param_size(dim))`` and returns ``(v_c, dv_c, ddv_c)``,
    each ``(B, dim)``.
    """

    name: str = "custom"

    @abc.abstractmethod
    def param_size(self, dim: int) -> int:
        """Length of one member's parameter vector."""

    def sample(self, rng: np.random.Generator, dim: int) -> np.ndarray:
        """Draw one member's parameters (shape ``(param_size(dim),)``) from ``rng``.

        Families that implement :meth:`from_uniforms` get this for free (one
        ``rng.random`` call); others override it.
        """
        k = self.n_uniforms(dim)
        if k is None:
            raise NotImplementedError(f"{type(self).__name__} must implement sample()")
        return self.from_uniforms(rng.random((1, k)), dim)[0]

    def n_uniforms(self, dim: int) -> int | None:
        """How many ``U[0, 1)`` numbers one member needs, if :meth:`from_uniforms` maps them
        to parameters (``None``: the family draws through :meth:`sample`)."""
        return None

    def from_uniforms(self, u: np.ndarray, dim: int) -> np.ndarray:
        """Parameters ``(m, param_size)`` from uniforms ``(m, n_uniforms(dim))``, vectorised.

        The batched reset draws each copy's uniforms from its own generator in one call and
        maps all copies at once, which is what keeps resets cheap at large batch.
        """
        raise NotImplementedError

    @abc.abstractmethod
    def evaluate(
        self, t: np.ndarray, params: np.ndarray, dim: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(v_c, dv_c, ddv_c)`` at times ``t`` for parameter rows ``params``."""

    @abc.abstractmethod
    def bounds(self) -> CommandBounds:
        """Assumption 1's bounds, valid for every member of the family and every dim."""

    def validate(self, dim: int) -> None:
        """Raise ``ValueError`` if this family cannot produce signals in ``dim`` dimensions
        (called by ``TransportConfig``, before any episode starts). Most families work in
        every dim, hence this default."""
        return None

    def to_record(self) -> dict:
        """This family as plain JSON data, ``{"name": ..., <constructor arguments>}``, for run
        records (:meth:`TransportConfig.to_record`). Only the built-in families can be
        recorded: a user's subclass is code, and records hold data only (``ValueError``)."""
        if COMMANDS.get(self.name) is not type(self):
            raise ValueError(
                f"{type(self).__name__} is not a built-in command family {sorted(COMMANDS)}; "
                "only those can be recorded as data"
            )
        params = {k: _plain(v) for k, v in vars(self).items() if not k.startswith("_")}
        return {"name": self.name, **params}

    @staticmethod
    def from_record(record: dict) -> VelocityCommand:
        """The family :meth:`to_record` wrote; ``ValueError`` naming an unknown family or
        argument."""
        if not isinstance(record, dict) or not isinstance(record.get("name"), str):
            raise ValueError(f"a command record must be a dict with a 'name', got {record!r}")
        params = {k: v for k, v in record.items() if k != "name"}
        cls = COMMANDS.get(record["name"])
        if cls is None:
            raise ValueError(
                f"unknown command {record['name']!r} in record; known: {sorted(COMMANDS)}"
            )
        try:  # arguments left out take the family's defaults
            command = cls(**params)
        except TypeError as exc:
            raise ValueError(f"bad arguments for command {record['name']!r}: {exc}") from None
        written = command.to_record()
        changed = sorted(k for k in params if written[k] != _plain(params[k]))
        if changed:
            raise ValueError(
                f"command record {record!r}: {changed} do not survive a round trip "
                f"(they become {[written[k] for k in changed]})"
            )
        return command

    def checked_bounds(self) -> CommandBounds:
        """:meth:`bounds` after checking it is three finite numbers >= 0 (``ValueError``
        naming the class otherwise): the env derives its observation space from them and
        checks user commands against them."""
        b = self.bounds()
        name = type(self).__name__
        if not isinstance(b, CommandBounds):
            raise ValueError(f"{name}.bounds() must return a CommandBounds, got {b!r}")
        for label in ("speed", "accel", "jerk"):
            x = getattr(b, label)
            if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
                raise ValueError(f"{name}.bounds().{label} must be a number, got {x!r}")
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"{name}.bounds().{label} must be finite and >= 0, got {x!r}")
        return b

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({fields})"

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and vars(self) == vars(other)

    def __hash__(self) -> int:
        return hash((type(self), tuple(sorted(vars(self).items()))))


class PaperCommand(VelocityCommand):
    """The paper's Section V command ``v_c(t) = -speed [cos(w t), sin(w t)]``, ``w = pi/10``.

    dim 3: the same circle in the plane tilted by 45 degrees about the x axis,
    ``-speed [cos wt, sin wt cos(pi/4), sin wt sin(pi/4)]`` (still ``|v_c| = speed``).
    dim 1: its first component, ``-speed cos(wt)``.
    """

    name = "paper"

    def __init__(self, speed: float = 1.0, angular_frequency: float = np.pi / 10):
        self.speed = _check_range("speed", speed)[0]
        self.angular_frequency = _check_range("angular_frequency", angular_frequency)[0]

    def param_size(self, dim: int) -> int:
        return 0

    def n_uniforms(self, dim: int) -> int:
        return 0

    def from_uniforms(self, u, dim):
        return np.empty((u.shape[0], 0))

    def evaluate(self, t, params, dim):
        w, s = self.angular_frequency, self.speed
        wt = w * np.asarray(t, dtype=float)
        c, sn = np.cos(wt), np.sin(wt)
        if dim == 1:
            basis = np.array([[1.0], [0.0]])
        elif dim == 2:
            basis = np.eye(2)
        else:
            h = np.sqrt(0.5)
            basis = np.array([[1.0, 0.0, 0.0], [0.0, h, h]])
        cs = np.stack([c, sn], axis=-1)
        dcs = np.stack([-sn, c], axis=-1)
        v = -s * cs @ basis
        dv = -s * w * dcs @ basis
        return v, dv, -(w * w) * v

    def bounds(self) -> CommandBounds:
        w, s = self.angular_frequency, self.speed
        return CommandBounds(s, s * w, s * w * w)


class ConstantCommand(VelocityCommand):
    """A constant velocity: random direction, magnitude uniform in ``speed``.

    Pass ``velocity=[...]`` to fix it instead (its length must match ``dim``).
    """

    name = "constant"

    def __init__(self, speed=(0.5, 1.0), velocity=None):
        self.speed = _check_range("speed", speed)
        if velocity is not None:
            vel = np.asarray(velocity, dtype=float)
            if vel.ndim != 1 or not np.all(np.isfinite(vel)):
                raise ValueError(f"velocity must be a finite 1-D vector, got {velocity!r}")
            velocity = tuple(float(x) for x in vel)
        self.velocity = velocity

    def param_size(self, dim: int) -> int:
        return dim

    def validate(self, dim: int) -> None:
        if self.velocity is not None and len(self.velocity) != dim:
            raise ValueError(
                f"ConstantCommand velocity has length {len(self.velocity)}, expected dim={dim}"
            )

    def n_uniforms(self, dim: int) -> int:
        return 0 if self.velocity is not None else 1 + _even(dim)

    def from_uniforms(self, u, dim):
        m = u.shape[0]
        if self.velocity is not None:
            self.validate(dim)
            return np.tile(np.asarray(self.velocity, dtype=float), (m, 1))
        fallback = np.eye(dim)[0]
        direction = _unit_rows(normals_from_uniforms(u[:, 1:])[:, :dim], fallback)
        return _lerp(self.speed, u[:, :1]) * direction

    def evaluate(self, t, params, dim):
        v = np.array(params, dtype=float, copy=True)
        zero = np.zeros_like(v)
        return v, zero, zero.copy()

    def bounds(self) -> CommandBounds:
        speed = self.speed[1]
        if self.velocity is not None:
            speed = float(np.linalg.norm(self.velocity))
        return CommandBounds(speed, 0.0, 0.0)


class _PlanarPeriodic(VelocityCommand):
    """Shared sampling for signals drawn in a random plane ``(u, w)`` with a random phase."""

    def param_size(self, dim: int) -> int:
        return 3 + 2 * dim  # speed, angular frequency, phase, u, w

    def _unpack(self, t, params, dim):
        params = np.asarray(params, dtype=float)
        speed, omega, phase = params[:, 0:1], params[:, 1:2], params[:, 2:3]
        u, w = params[:, 3 : 3 + dim], params[:, 3 + dim : 3 + 2 * dim]
        theta = omega * np.asarray(t, dtype=float)[:, None] + phase
        return speed, omega, theta, u, w


class CircleCommand(_PlanarPeriodic):
    """Circular motion: ``v_c = s (cos(th) u + sin(th) w)``, ``th = w_c t + phi``.

    Speed ``s`` uniform in ``speed``, path radius ``r`` uniform in ``radius`` (so the angular
    frequency is ``s / r``), random sense of rotation, random phase and (in 3D) a random plane
    (in 2D the phase already covers every orientation).
    In 1D the signal is the projection ``s cos(th)``. The paper's command is the member
    ``s=1, r=10/pi``.
    """

    name = "circle"

    def __init__(self, speed=(0.5, 1.0), radius=(1.5, 5.0)):
        self.speed = _check_range("speed", speed)
        self.radius = _check_range("radius", radius)

    def n_uniforms(self, dim: int) -> int:
        return 4 + _plane_uniforms(dim)  # speed, radius, sense, phase, plane

    def from_uniforms(self, u, dim):
        s = _lerp(self.speed, u[:, 0])
        omega = s / _lerp(self.radius, u[:, 1]) * np.where(u[:, 2] < 0.5, 1.0, -1.0)
        head = np.stack([s, omega, 2.0 * np.pi * u[:, 3]], axis=1)
        return np.concatenate([head, _planes(u[:, 4:], dim)], axis=1)

    def evaluate(self, t, params, dim):
        s, om, th, u, w = self._unpack(t, params, dim)
        c, sn = np.cos(th), np.sin(th)
        v = s * (c * u + sn * w)
        dv = s * om * (c * w - sn * u)
        return v, dv, -(om * om) * v

    def bounds(self) -> CommandBounds:
        s = self.speed[1]
        w = s / self.radius[0]
        return CommandBounds(s, s * w, s * w * w)


class LissajousCommand(_PlanarPeriodic):
    """Figure-eight: ``v_c = s/sqrt(2) (cos(th) u + cos(2 th) w)``, ``th = 2pi t / T + phi``.

    The position integrates to ``sin(th) u + sin(2 th) w / 2`` scaled, a figure-eight.
    ``T`` uniform in ``period``, speed scale ``s`` uniform in ``speed``.
    """

    name = "lissajous"

    def __init__(self, speed=(0.5, 1.0), period=(15.0, 30.0)):
        self.speed = _check_range("speed", speed)
        self.period = _check_range("period", period)

    def n_uniforms(self, dim: int) -> int:
        return 3 + _plane_uniforms(dim)  # speed, period, phase, plane

    def from_uniforms(self, u, dim):
        s = _lerp(self.speed, u[:, 0])
        omega = 2.0 * np.pi / _lerp(self.period, u[:, 1])
        head = np.stack([s, omega, 2.0 * np.pi * u[:, 2]], axis=1)
        return np.concatenate([head, _planes(u[:, 3:], dim)], axis=1)

    def evaluate(self, t, params, dim):
        s, om, th, u, w = self._unpack(t, params, dim)
        a = s / np.sqrt(2.0)
        v = a * (np.cos(th) * u + np.cos(2 * th) * w)
        dv = a * om * (-np.sin(th) * u - 2.0 * np.sin(2 * th) * w)
        ddv = a * om * om * (-np.cos(th) * u - 4.0 * np.cos(2 * th) * w)
        return v, dv, ddv

    def bounds(self) -> CommandBounds:
        a = self.speed[1] / np.sqrt(2.0)
        w = 2.0 * np.pi / self.period[0]
        # |(-sin th, -2 sin 2th)| <= sqrt(1 + 4), |(-cos th, -4 cos 2th)| <= sqrt(1 + 16)
        return CommandBounds(self.speed[1], a * w * np.sqrt(5.0), a * w * w * np.sqrt(17.0))


class RandomSmoothCommand(VelocityCommand):
    """A random smooth signal: per component a sum of ``n_components`` sinusoids.

    ``v_c,d(t) = sum_k a_dk sin(w_dk t + phi_dk)`` with frequencies uniform in
    ``angular_frequency`` and amplitudes scaled so that ``sum_k |a_dk| = speed / sqrt(dim)``.
    Hence ``|v_c| <= speed``, ``|dv_c| <= speed w_max``, ``|ddv_c| <= speed w_max^2``.
    """

    name = "random_smooth"

    def __init__(self, speed: float = 1.0, angular_frequency=(0.1, 0.6), n_components: int = 3):
        self.speed = _check_range("speed", speed)[0]
        self.angular_frequency = _check_range("angular_frequency", angular_frequency)
        if not isinstance(n_components, int | np.integer) or n_components < 1:
            raise ValueError(f"n_components must be a positive integer, got {n_components!r}")
        self.n_components = int(n_components)

    def param_size(self, dim: int) -> int:
        return 3 * self.n_components * dim

    def n_uniforms(self, dim: int) -> int:
        return 4 * dim * self.n_components  # amplitude, sign, frequency, phase

    def from_uniforms(self, u, dim):
        m, k = u.shape[0], self.n_components
        u = u.reshape(m, 4, dim, k)
        amp = (0.2 + 0.8 * u[:, 0]) * np.where(u[:, 1] < 0.5, 1.0, -1.0)
        amp *= self.speed / np.sqrt(dim) / np.abs(amp).sum(axis=2, keepdims=True)
        omega = _lerp(self.angular_frequency, u[:, 2])
        phase = 2.0 * np.pi * u[:, 3]
        return np.concatenate(
            [amp.reshape(m, -1), omega.reshape(m, -1), phase.reshape(m, -1)], axis=1
        )

    def evaluate(self, t, params, dim):
        k = self.n_components
        p = np.asarray(params, dtype=float).reshape(-1, 3, dim, k)
        amp, omega, phase = p[:, 0], p[:, 1], p[:, 2]
        th = omega * np.asarray(t, dtype=float)[:, None, None] + phase
        s, c = np.sin(th), np.cos(th)
        v = (amp * s).sum(-1)
        dv = (amp * omega * c).sum(-1)
        ddv = -(amp * omega * omega * s).sum(-1)
        return v, dv, ddv

    def bounds(self) -> CommandBounds:
        w = self.angular_frequency[1]
        return CommandBounds(self.speed, self.speed * w, self.speed * w * w)


COMMANDS: dict[str, type[VelocityCommand]] = {
    cls.name: cls
    for cls in (PaperCommand, ConstantCommand, CircleCommand, LissajousCommand, RandomSmoothCommand)
}


def _plain(value):
    """Tuples and numpy scalars as JSON-able lists and floats."""
    if isinstance(value, tuple | list | np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, bool | str) or value is None:
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    return float(value)


def make_command(command: str | dict | VelocityCommand) -> VelocityCommand:
    """Resolve a command name (one of :data:`COMMANDS`), a command record
    (``{"name": ..., <arguments>}``, see :meth:`VelocityCommand.to_record`) or pass an
    instance through."""
    if isinstance(command, VelocityCommand):
        return command
    if isinstance(command, dict):
        return VelocityCommand.from_record(command)
    if isinstance(command, str):
        try:
            return COMMANDS[command]()
        except KeyError:
            raise ValueError(
                f"unknown command {command!r}; known commands: {sorted(COMMANDS)} "
                "(or pass a VelocityCommand instance)"
            ) from None
    raise TypeError(
        f"command must be a name in {sorted(COMMANDS)}, a command record dict or a "
        "VelocityCommand, "
        f"got {type(command).__name__}"
    )
