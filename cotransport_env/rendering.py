"""Pictures of the transport task: one pure frame function, a trail, a window for "human" mode.

:func:`render_frame` draws one scene from plain arrays and returns an ``(H, W, 3)`` uint8 image;
it knows nothing about environments, so the single env, the vector env (one frame per sub-env,
put side by side with :func:`tile_frames`) and the PettingZoo env all draw the same picture.
:class:`Renderer` adds what a running env needs: the object's fading :class:`Trail` and, for
``render_mode="human"``, the pygame window and its clock.

The view is from above (x right, y up), drawn to scale and centred on the object: the object
and the robots are circles of their radii, coloured lines (spokes) from the object centre along
each robot's contact direction ``l_i`` end in a thin ring at ``p_o + l_i (D + D_o)`` (the
formation slot), the command ``v_c`` (thick orange) and the object velocity ``v_o`` (thin blue)
are arrows from the object centre whose length is the distance covered in one second.
In 3D the robots' brightness shows their height relative to the object (lighter is higher),
a gauge on the right shows the heights to scale, and the object is translucent so robots
below it stay visible; in 1D everything lies on the horizontal axis.

pygame is imported only when something is drawn (never at package import); without it
:class:`gymnasium.error.DependencyNotInstalled` names the extra to install.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from gymnasium.error import DependencyNotInstalled

from cotransport_env.config import TransportConfig

__all__ = [
    "DEFAULT_SIZE",
    "DEFAULT_TRAIL_SECONDS",
    "DEFAULT_VIEW_WIDTH",
    "RENDER_MODES",
    "ROBOT_COLORS",
    "Renderer",
    "Trail",
    "ViewTransform",
    "import_pygame",
    "render_frame",
    "tile_frames",
]

RENDER_MODES = ("human", "rgb_array")
DEFAULT_SIZE = (600, 600)
# Robots stay within max_separation (3 m) of the object the camera follows: 7 m shows them all.
DEFAULT_VIEW_WIDTH = 7.0
DEFAULT_TRAIL_SECONDS = 10.0
# The trail is sampled at most this often; a 1 ms control period would otherwise store and
# draw 10,000 points for 10 s of path.
TRAIL_SAMPLE_SECONDS = 0.05
# Pixel coordinates are clipped to this range: pygame.gfxdraw takes 16-bit coordinates, and a
# diverged (or NaN) state must still draw.
_PIXEL_LIMIT = 30_000.0

BACKGROUND = (250, 250, 250)
GRID = (228, 228, 228)
AXIS = (170, 170, 170)
OBJECT = (160, 160, 160)
OBJECT_EDGE = (80, 80, 80)
COMMAND = (255, 127, 14)
VELOCITY = (31, 119, 180)
TRAIL = (110, 110, 110)
TEXT = (20, 20, 20)
# Robot i is drawn in ROBOT_COLORS[i % len]: distinct from the arrows and the object.
ROBOT_COLORS = (
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
    (100, 100, 220),
)

_FONTS: dict[int, object] = {}


def import_pygame():
    """Import and return pygame, or raise ``DependencyNotInstalled`` naming the extra."""
    # pygame prints a banner on import; scripts that render should not print it.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
        import pygame.gfxdraw
    except ImportError as exc:
        raise DependencyNotInstalled(
            'pygame is not installed; rendering needs it: pip install "cotransport-env[render]"'
        ) from exc
    return pygame


def project(points) -> np.ndarray:
    """World points ``(..., dim)`` to the drawing plane ``(..., 2)``: 1D on y = 0, 3D drops z."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] not in (1, 2, 3):
        raise ValueError(f"points must have a last axis of length 1, 2 or 3, got shape {p.shape}")
    if p.shape[-1] == 1:
        return np.concatenate([p, np.zeros_like(p)], axis=-1)
    return p[..., :2]


@dataclass(frozen=True)
class ViewTransform:
    """The world-to-pixel map of a frame: ``scale`` px per metre, ``center`` (m) mid-frame.

    Pixel coordinates are ``(column, row)`` with rows growing downwards (world y up).
    """

    center: tuple[float, float]
    scale: float
    size: tuple[int, int]

    @classmethod
    def following(
        cls, object_pos, size=DEFAULT_SIZE, view_width: float = DEFAULT_VIEW_WIDTH
    ) -> ViewTransform:
        """The camera of :func:`render_frame`: ``view_width`` metres across, on the object."""
        size = _check_size(size)
        view_width = _check_positive("view_width", view_width)
        c = project(object_pos)
        if c.shape != (2,):
            raise ValueError(f"object_pos must have shape (dim,), got {np.shape(object_pos)}")
        if not np.isfinite(c).all():
            c = np.zeros(2)  # a diverged object: show the origin rather than fail
        return cls((float(c[0]), float(c[1])), size[0] / view_width, size)

    def to_pixel(self, points) -> np.ndarray:
        """World points ``(..., dim)`` to float pixel coordinates ``(..., 2)``."""
        p = project(points)
        out = np.empty_like(p)
        out[..., 0] = self.size[0] / 2 + (p[..., 0] - self.center[0]) * self.scale
        out[..., 1] = self.size[1] / 2 - (p[..., 1] - self.center[1]) * self.scale
        return out


class Trail:
    """The object's recent path: a bounded deque, appended every ``stride``-th :meth:`record`."""

    def __init__(self, maxlen: int, stride: int = 1):
        for name, value in (("maxlen", maxlen), ("stride", stride)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"{name} must be an int, got {type(value).__name__}")
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.stride = int(stride)
        self._points: deque[np.ndarray] = deque(maxlen=int(maxlen))
        self._count = 0

    def reset(self, position) -> None:
        """Forget the path; it starts again at ``position``."""
        self._points.clear()
        self._count = 0
        self._points.append(np.array(position, dtype=np.float64))

    def record(self, position) -> None:
        """Called once per control step (the cheap hot-path hook)."""
        self._count += 1
        if self._count >= self.stride:
            self._count = 0
            # A copy: the simulator may overwrite its state arrays in place.
            self._points.append(np.array(position, dtype=np.float64))

    def __len__(self) -> int:
        return len(self._points)

    def as_array(self, dim: int) -> np.ndarray:
        """The stored points, oldest first, ``(T, dim)``."""
        if not self._points:
            return np.zeros((0, dim))
        return np.stack(self._points)


def render_frame(
    robot_pos,
    object_pos,
    object_vel,
    command_vel,
    *,
    config: TransportConfig,
    trail=None,
    time: float = 0.0,
    tracking_error: float | None = None,
    size: tuple[int, int] = DEFAULT_SIZE,
    view_width: float = DEFAULT_VIEW_WIDTH,
) -> np.ndarray:
    """Draw one scene and return it as an ``(H, W, 3)`` uint8 array (``size = (W, H)``).

    ``robot_pos`` is ``(N, dim)``, ``object_pos``, ``object_vel`` and ``command_vel`` are
    ``(dim,)``, ``trail`` is ``(T, dim)`` (oldest first; the current object position is
    appended when drawn), ``time`` is in s. ``tracking_error`` defaults to ``|v_o - v_c|``.
    The world-to-pixel map is :meth:`ViewTransform.following` ``(object_pos, size, view_width)``.
    Raises ``TypeError`` / ``ValueError`` for a wrong config, shape or size.
    """
    if not isinstance(config, TransportConfig):
        raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
    n, d = config.n_robots, config.dim
    robots = _as_array("robot_pos", robot_pos, (n, d))
    obj = _as_array("object_pos", object_pos, (d,))
    v_o = _as_array("object_vel", object_vel, (d,))
    v_c = _as_array("command_vel", command_vel, (d,))
    path = np.zeros((0, d)) if trail is None else _as_array("trail", trail, (None, d))
    if tracking_error is None:
        tracking_error = float(np.linalg.norm(v_o - v_c))
    pg = import_pygame()
    view = ViewTransform.following(obj, size, view_width)
    surface = pg.Surface(view.size)
    _draw_scene(pg, surface, view, config, robots, obj, v_o, v_c, path, float(time), tracking_error)
    # surfarray is (W, H, 3); images are (H, W, 3).
    return np.ascontiguousarray(pg.surfarray.array3d(surface).transpose(1, 0, 2))


def tile_frames(frames: Sequence[np.ndarray], ncols: int | None = None, gap: int = 2) -> np.ndarray:
    """Put equally sized ``(H, W, 3)`` frames in a grid (row-major), ``gap`` px apart.

    ``ncols`` defaults to ``ceil(sqrt(len(frames)))``; empty cells and gaps are dark grey.
    """
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("tile_frames needs at least one frame")
    shape = frames[0].shape
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"frames must have shape (H, W, 3), got {shape}")
    for i, f in enumerate(frames):
        if f.shape != shape:
            raise ValueError(f"frame {i} has shape {f.shape}, frame 0 has {shape}")
    if ncols is None:
        ncols = math.ceil(math.sqrt(len(frames)))
    for name, value, low in (("ncols", ncols, 1), ("gap", gap, 0)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    ncols = min(int(ncols), len(frames))
    nrows = math.ceil(len(frames) / ncols)
    h, w = shape[:2]
    out = np.full((nrows * h + (nrows - 1) * gap, ncols * w + (ncols - 1) * gap, 3), 60, np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, ncols)
        out[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = f
    return out


class Renderer:
    """Draws one environment's scene: owns the object's trail and, in "human" mode, a window.

    The env calls :meth:`reset` on reset and :meth:`record` once per step, then :meth:`render`
    with its state: ``"rgb_array"`` returns the frame, ``"human"`` shows it at ``fps`` frames per
    second (default ``1 / control_dt``, real time) and returns ``None``. :meth:`show`
    displays any frame (a vector env's tiles, say). pygame is imported here, so a missing
    pygame fails when the env is made, not at its first frame.
    """

    def __init__(
        self,
        config: TransportConfig,
        render_mode: str = "rgb_array",
        *,
        size: tuple[int, int] = DEFAULT_SIZE,
        view_width: float = DEFAULT_VIEW_WIDTH,
        trail_seconds: float = DEFAULT_TRAIL_SECONDS,
        fps: float | None = None,
        caption: str = "CoTransport-v1",
    ):
        if not isinstance(config, TransportConfig):
            raise TypeError(f"config must be a TransportConfig, got {type(config).__name__}")
        if render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.size = _check_size(size)
        self.view_width = _check_positive("view_width", view_width)
        trail_seconds = _check_positive("trail_seconds", trail_seconds)
        self.fps = 1.0 / config.control_dt if fps is None else _check_positive("fps", fps)
        self.caption = str(caption)
        stride = max(1, round(TRAIL_SAMPLE_SECONDS / config.control_dt))
        self.trail = Trail(max(2, math.ceil(trail_seconds / (stride * config.control_dt))), stride)
        import_pygame()  # fail now, not at the first frame
        self._window = None
        self._clock = None

    def __getstate__(self):
        # Picklable (deepcopy, subprocess envs): the window stays with the original.
        return {**self.__dict__, "_window": None, "_clock": None}

    def reset(self, object_pos) -> None:
        self.trail.reset(object_pos)

    def record(self, object_pos) -> None:
        self.trail.record(object_pos)

    def render(
        self, robot_pos, object_pos, object_vel, command_vel, time, tracking_error=None
    ) -> np.ndarray | None:
        frame = render_frame(
            robot_pos,
            object_pos,
            object_vel,
            command_vel,
            config=self.config,
            trail=self.trail.as_array(self.config.dim),
            time=time,
            tracking_error=tracking_error,
            size=self.size,
            view_width=self.view_width,
        )
        if self.render_mode == "rgb_array":
            return frame
        self.show(frame)
        return None

    def show(self, frame: np.ndarray) -> None:
        """Display an ``(H, W, 3)`` uint8 frame in the window (opened on first use)."""
        pg = import_pygame()
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frame must have shape (H, W, 3), got {frame.shape}")
        wh = (frame.shape[1], frame.shape[0])
        if self._window is None or self._window.get_size() != wh:
            try:
                pg.display.init()
                self._window = pg.display.set_mode(wh)
            except pg.error as exc:
                raise RuntimeError(
                    f"cannot open a pygame window ({exc}); on a machine without a display set "
                    "SDL_VIDEODRIVER=dummy or use render_mode='rgb_array'"
                ) from exc
            pg.display.set_caption(self.caption)
            self._clock = pg.time.Clock()
        self._window.blit(pg.surfarray.make_surface(frame.transpose(1, 0, 2)), (0, 0))
        pg.event.pump()  # keeps the OS from marking the window as not responding
        self._clock.tick(self.fps)
        pg.display.flip()

    def close(self) -> None:
        """Close the window, if any (safe to call twice; a later frame reopens it)."""
        if self._window is not None:
            # display.quit, not pygame.quit: other renderers in the process keep their fonts.
            import_pygame().display.quit()
            self._window = None
            self._clock = None


# ---------------------------------------------------------------------- drawing internals
def _draw_scene(pg, surface, view, cfg, robots, obj, v_o, v_c, trail, time, error) -> None:
    gfx = pg.gfxdraw
    h = view.size[1]
    surface.fill(BACKGROUND)
    _draw_grid(pg, surface, view, cfg.dim)
    _draw_trail(pg, surface, view, np.vstack([trail, obj[None]]))

    center = _pixel(view, obj)
    dirs = cfg.direction_matrix
    slots = _pixel(view, obj + dirs * cfg.contact_radius)
    rim = _pixel(view, obj + dirs * cfg.object_radius)
    r_robot = _radius(cfg.robot_radius * view.scale)
    r_object = _radius(cfg.object_radius * view.scale)
    colors = [ROBOT_COLORS[i % len(ROBOT_COLORS)] for i in range(cfg.n_robots)]
    for (x, y), color in zip(slots, colors, strict=True):
        gfx.aacircle(surface, x, y, r_robot, color)

    # Top view: what is higher covers what is lower, so draw in order of height.
    height = (robots[:, 2] - obj[2]) if cfg.dim == 3 else np.zeros(cfg.n_robots)
    order = np.argsort(height, kind="stable")
    robot_px = _pixel(view, robots)
    below = [i for i in order if height[i] < 0]
    above = [i for i in order if height[i] >= 0]
    for i in below:
        _disc(gfx, surface, robot_px[i], r_robot, _shade(colors[i], height[i] / cfg.contact_radius))
    # In 3D the object is translucent so robots under it stay visible.
    alpha = 170 if cfg.dim == 3 else 255
    _disc(gfx, surface, center, r_object, (*OBJECT, alpha), (*OBJECT_EDGE, 255))
    for (x, y), color in zip(rim, colors, strict=True):
        pg.draw.line(surface, color, center, (x, y), 2)
    for i in above:
        _disc(gfx, surface, robot_px[i], r_robot, _shade(colors[i], height[i] / cfg.contact_radius))

    width = max(2, round(h / 200))
    _arrow(pg, surface, view, center, v_c, COMMAND, 2 * width)
    _arrow(pg, surface, view, center, v_o, VELOCITY, width)
    if cfg.dim == 3:
        _draw_height_gauge(pg, surface, cfg, obj, robots, colors)
    _draw_text(pg, surface, view, cfg, obj, time, error, width)


def _draw_grid(pg, surface, view, dim) -> None:
    """A 1 m grid (5 m when zoomed out): without it a following camera hides the motion."""
    w, h = view.size
    step = 1.0 if view.scale >= 12 else 5.0
    cx, cy = view.center
    half_w, half_h = w / 2 / view.scale, h / 2 / view.scale
    for k in range(math.floor((cx - half_w) / step), math.ceil((cx + half_w) / step) + 1):
        col = round(w / 2 + (k * step - cx) * view.scale)
        pg.draw.line(surface, GRID, (col, 0), (col, h), 1)
    for k in range(math.floor((cy - half_h) / step), math.ceil((cy + half_h) / step) + 1):
        row = round(h / 2 - (k * step - cy) * view.scale)
        pg.draw.line(surface, AXIS if dim == 1 and k == 0 else GRID, (0, row), (w, row), 1)


def _draw_trail(pg, surface, view, path, bands: int = 24) -> None:
    """The path as a polyline in ``bands`` pieces that fade into the background with age."""
    pts = _pixel(view, path)
    n = len(pts)
    if n < 2:
        return
    bands = min(bands, n - 1)
    edges = np.linspace(0, n - 1, bands + 1).round().astype(int)
    for b in range(bands):
        color = _mix(BACKGROUND, TRAIL, (b + 1) / bands)
        pg.draw.lines(surface, color, False, pts[edges[b] : edges[b + 1] + 1].tolist(), 2)


def _arrow(pg, surface, view, start, vec, color, width) -> None:
    """An arrow from pixel ``start`` for velocity ``vec`` (m/s), one second long."""
    plane = project(vec)
    dx, dy = plane[0] * view.scale, -plane[1] * view.scale
    length = math.hypot(dx, dy)
    if not math.isfinite(length) or length < 2:
        return
    ux, uy = dx / length, dy / length
    head = min(length, 2.5 * width + 8)
    sx, sy = start
    bx, by = sx + ux * (length - head), sy + uy * (length - head)  # base of the head
    ex, ey = sx + ux * length, sy + uy * length
    if length > head:
        pg.draw.line(surface, color, (sx, sy), (bx, by), width)
    half = 0.55 * head
    tip = [(ex, ey), (bx - uy * half, by + ux * half), (bx + uy * half, by - ux * half)]
    tip = [tuple(int(v) for v in np.clip(np.round(p), -_PIXEL_LIMIT, _PIXEL_LIMIT)) for p in tip]
    pg.gfxdraw.filled_polygon(surface, tip, color)
    pg.gfxdraw.aapolygon(surface, tip, color)


def _draw_height_gauge(pg, surface, cfg, obj, robots, colors) -> None:
    """3D: heights relative to the object on a vertical scale at the right edge.

    The object is a bar of its height, robots are dots at their centres' heights.
    """
    w, h = surface.get_size()
    top, bottom = 0.25 * h, 0.75 * h
    span = cfg.contact_radius + cfg.robot_radius  # the formation's reach above and below
    scale = (bottom - top) / (2 * span)
    x = w - max(12, w // 25)
    mid = (top + bottom) / 2
    pg.draw.line(surface, AXIS, (x, top), (x, bottom), 1)
    half = max(1, round(cfg.object_radius * scale))
    pg.draw.rect(surface, OBJECT, pg.Rect(x - 4, round(mid) - half, 9, 2 * half))
    r = max(3, h // 100)  # markers, not to scale: the gauge is narrow
    for i in range(cfg.n_robots):
        dz = float(np.clip(robots[i, 2] - obj[2], -span, span))
        pg.draw.circle(surface, colors[i], (x, round(mid - dz * scale)), r)
    label = _font(pg, max(10, h // 40)).render("z", True, TEXT)
    surface.blit(label, (x - label.get_width() // 2, round(top) - label.get_height() - 4))


def _draw_text(pg, surface, view, cfg, obj, time, error, width) -> None:
    w, h = surface.get_size()
    font = _font(pg, max(12, h // 24))
    margin = max(4, h // 60)
    lines = [f"t = {time:.2f} s", f"|v_o - v_c| = {error:.3f} m/s"]
    if cfg.dim == 3:
        lines.append(f"z_o = {obj[2]:.2f} m")
    y = margin
    for text in lines:
        img = font.render(text, True, TEXT)
        surface.blit(img, (margin, y))
        y += img.get_height() + 2
    # Legend (bottom left) and a 1 m scale bar (bottom right).
    small = _font(pg, max(10, h // 30))
    y = h - margin - 2 * (small.get_height() + 2)
    for name, color, lw in (("v_c command", COMMAND, 2 * width), ("v_o object", VELOCITY, width)):
        mid = y + small.get_height() // 2
        pg.draw.line(surface, color, (margin, mid), (margin + 30, mid), lw)
        surface.blit(small.render(name, True, TEXT), (margin + 36, y))
        y += small.get_height() + 2
    bar = round(view.scale)  # 1 m
    if bar < w // 3:
        x1, row = w - margin, h - margin - small.get_height() // 2
        pg.draw.line(surface, TEXT, (x1 - bar, row), (x1, row), 2)
        for x in (x1 - bar, x1):
            pg.draw.line(surface, TEXT, (x, row - 4), (x, row + 4), 2)
        label = small.render("1 m", True, TEXT)
        surface.blit(label, (x1 - bar // 2 - label.get_width() // 2, row - 6 - label.get_height()))


def _font(pg, size: int):
    # Fonts are cached (loading one takes milliseconds) and rebuilt if pygame.font was shut down.
    if not pg.font.get_init():
        pg.font.init()
        _FONTS.clear()
    if size not in _FONTS:
        _FONTS[size] = pg.font.Font(None, size)
    return _FONTS[size]


def _pixel(view, points) -> np.ndarray:
    """Integer pixel coordinates, finite and in gfxdraw's 16-bit range."""
    px = np.nan_to_num(view.to_pixel(points), nan=0.0, posinf=_PIXEL_LIMIT, neginf=-_PIXEL_LIMIT)
    return np.clip(np.round(px), -_PIXEL_LIMIT, _PIXEL_LIMIT).astype(int)


def _radius(pixels: float) -> int:
    return int(min(max(1, round(pixels)), _PIXEL_LIMIT))


def _disc(gfx, surface, center, radius, fill, edge=None) -> None:
    x, y = int(center[0]), int(center[1])
    gfx.filled_circle(surface, x, y, radius, fill)
    gfx.aacircle(surface, x, y, radius, edge if edge is not None else _mix(fill[:3], TEXT, 0.5))


def _mix(a, b, t: float) -> tuple[int, int, int]:
    return tuple(round(x + (y - x) * t) for x, y in zip(a, b, strict=True))


def _shade(color, rel_height: float) -> tuple[int, int, int]:
    """Lighter above the object, darker below (3D top view); unchanged at its height."""
    t = 0.5 * float(np.clip(rel_height, -1.0, 1.0))
    return _mix(color, (255, 255, 255), t) if t >= 0 else _mix(color, (0, 0, 0), -t)


def _as_array(name: str, value, shape: tuple) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if arr.ndim != len(shape) or any(
        s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
    ):
        want = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = size
    except (TypeError, ValueError) as exc:
        raise TypeError(f"size must be a pair (width, height), got {size!r}") from exc
    for name, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise TypeError(f"size {name} must be an int, got {type(v).__name__}")
        if v < 16:
            raise ValueError(f"size {name} must be >= 16 pixels, got {v}")
    return int(w), int(h)


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)
