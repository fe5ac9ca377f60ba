"""The compiled kernels' rules, one per built-in rule of :mod:`cotransport_env.task`, and the
generator that makes ``cotransport_env/_kernels.py`` from them.

Each observation field, reward term, termination rule, action stage, sensor and info field
of the built-in declaration (``task.builtin()``) has one :class:`KernelRule` here: the
kernel's text of that rule, and the :func:`fingerprint` of the numpy rule it implements.
:func:`render` writes both step kernels (nominal and scenario), the observation and the reset
kernels from ``kernel_template.py.in`` with the rules in the declaration's order, and the
layout they write (observation offsets and size, the columns of ``terms``, the termination
codes, the info keys) follows from that order. ``python -m cotransport_env.kernel_rules``
regenerates the file; ``tests/test_kernel_rules.py`` checks that it is current. (The package
imports the generated file, ``sim`` binds its ``act_into`` and ``info_row_from``: where a
broken render stops the import, restore the file from git and render again.)

Changing a built-in rule of ``task.py`` changes its fingerprint: :func:`kernel_mismatch`
(asked by ``TransportSim`` before it runs a kernel) then reports the rule, and the sim runs
the numpy reference with a :class:`~cotransport_env.compiled.BackendFallbackWarning` until
the rule here is brought in line (its code and its ``numpy`` fingerprint) and the file is
regenerated. Adding a field or a term to the built-in task is one entry in ``task.py`` and
one rule here.

Rule texts:

- observation: an expression of one component, ``i`` the robot (per-robot fields) and ``k``
  the axis, reading the world through ``ROBOT_POS(i, k)``, ``OBJECT_POS(k)``,
  ``OBJECT_VEL(k)``, ``COMMAND_VEL(k)``, ``COMMAND_ACC(k)`` (a sensor's state reads as
  sensed in the kernels that apply sensor noise);
- reward term: statements that set ``{r}`` from the step's scalars (``e_norm``, ``speed2``,
  ``dmin``, ``dmax``, ``ls``, ``st``, ``ended``, ``episode_steps`` and the entries of
  ``step_params`` as the kernel names them: ``w_action``, ``w_pen``, ``term_scale``, ...,
  the sums ``buf[o_sums + j_action]`` (action squares) and ``buf[o_sums + j_pen]``
  (penetrations) where ``j_action``/``j_pen`` are not -1);
- termination rule: an expression of the same scalars, true where the rule fires;
- action stage: statements changing ``v`` (the velocity of robot ``i``, axis ``k``,
  component ``j = i * d + k`` of copy ``b``), and ``setup`` run once per copy;
- sensor: no text (the noise is ``task.sensor_normals`` of the sensor's stream, its place in
  ``task.SENSORS``); info field: a Python expression of ``sim``, ``out``, ``index``,
  ``code``.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import io
import re
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "RULES",
    "KernelRule",
    "KernelRules",
    "fingerprint",
    "main",
    "render",
]

_HERE = Path(__file__).resolve().parent
TEMPLATE = _HERE / "kernel_template.py.in"
GENERATED = _HERE / "_kernels.py"


@dataclass(frozen=True)
class KernelRule:
    """The kernel's text of one built-in rule (see the module docstring for what ``code``
    may read), and the :func:`fingerprint` of the declaration entry it implements."""

    name: str
    numpy: str
    code: str = ""
    setup: str = ""  # action stages: run once per copy, before the robots' components


@dataclass(frozen=True)
class KernelRules:
    """The rules of each kind, by name; :func:`render` takes them in the declaration's order."""

    observation: tuple[KernelRule, ...]
    reward_terms: tuple[KernelRule, ...]
    termination_rules: tuple[KernelRule, ...]
    action_stages: tuple[KernelRule, ...]
    sensors: tuple[KernelRule, ...]
    info_fields: tuple[KernelRule, ...]

    def replace(self, **changes) -> KernelRules:
        return dataclasses.replace(self, **changes)


RULES = KernelRules(
    observation=(
        KernelRule("robot_rel_pos", "e1750bb018429e1a", "ROBOT_POS(i, k) - OBJECT_POS(k)"),
        KernelRule("object_vel", "ff152fac3bf765d4", "OBJECT_VEL(k)"),
        KernelRule("command_vel", "8460f2aab8fc148e", "COMMAND_VEL(k)"),
        KernelRule("command_acc", "1fd3476085b13e4a", "COMMAND_ACC(k)"),
        KernelRule("tracking_error", "8501c1f7beb7b6bb", "OBJECT_VEL(k) - COMMAND_VEL(k)"),
        # The observation options: ``r`` the block (an int option's), after the fixed fields.
        KernelRule("last_action", "17b81307d0e28f8d", "LAST_ACTION(r, i, k)"),
        KernelRule("robot_vel", "7dbc18f07213a88c", "ROBOT_VEL(i, k)"),
    ),
    reward_terms=(
        KernelRule("reward_tracking", "49df73a00468dbf5", "{r} = -e_norm"),
        KernelRule(
            "reward_action",
            "31757170d924a2b8",
            "{r} = 0.0\nif j_action >= 0:  # (a * a).mean(axis=1)\n"
            "    {r} = -w_action * (buf[o_sums + j_action] / nd)",
        ),
        KernelRule(
            "reward_penetration",
            "f6a060ac777376fa",
            "{r} = 0.0\nif j_pen >= 0:\n    {r} = -w_pen * buf[o_sums + j_pen]",
        ),
        KernelRule(
            "reward_termination",
            "2427336fd6cc5faf",
            "{r} = 0.0\nif ended:\n    {r} = term_scale * (episode_steps - st)",
        ),
    ),
    termination_rules=(
        KernelRule("separation", "41bef34ae1be4983", "not (dmax <= sep2)"),
        KernelRule("object_speed", "f666538231c844ba", "not (speed2 <= speed2_max)"),
        KernelRule("lost_contact", "26ea7f5d8668b59e", "lost_limit >= 0 and ls >= lost_limit"),
    ),
    action_stages=(
        KernelRule(
            "speed_limits",
            "4ace3e5be96b7dc6",
            "if speed_limits:\n    v = v * speed_scale[b, i]",
        ),
        KernelRule(
            "delay",
            "e48239b0a1dbca05",
            "if n_delay > 0:  # history[b, r * nd + j]: the command r + 1 steps ago\n"
            "    now = v\n"
            "    lag = action_delay[b]\n"
            "    if lag > 0:\n"
            "        v = history[b, (lag - 1) * nd + j]\n"
            "    for r in range(n_delay - 1, 0, -1):\n"
            "        history[b, r * nd + j] = history[b, (r - 1) * nd + j]\n"
            "    history[b, j] = now",
        ),
        KernelRule(
            "failure",
            "bd16d898bcd86f09",
            "if i == failed:\n    v = 0.0",
            setup="# The robot whose velocity is zero (the failure stage), -1 for none.\n"
            "failed = -1\n"
            "if fails and failure[b, 0] >= 0 and steps[b] >= failure[b, 1]:\n"
            "    failed = failure[b, 0]",
        ),
    ),
    sensors=(
        KernelRule("robot_pos", "8ba1377a6eb1a338"),
        KernelRule("object_vel", "76ba2e1f45c12f57"),
        KernelRule("robot_vel", "81a8ea91f697db38"),
    ),
    info_fields=(
        KernelRule("tracking_error", "2584175d1c047876", "float(out.err[index])"),
        KernelRule("object_position", "5796ed2f6ff1873f", "sim.object_pos[index].copy()"),
        KernelRule("object_velocity", "eeeda95edbce789a", "sim.object_vel[index].copy()"),
        KernelRule("command_velocity", "fca93b339438395e", "sim.command_vel[index].copy()"),
        KernelRule("command_acceleration", "c908cfe9ccc8d225", "sim.command_acc[index].copy()"),
        KernelRule("penetration", "9258f0b36dbc8639", "out.pen[index].copy()"),
        KernelRule("time", "060f5c956ae1e6f4", "float(sim.time[index])"),
        KernelRule(
            "termination_reason",
            "15c05cb49916b108",
            'TERMINATION_REASONS[code - 1] if code else ""',
        ),
        KernelRule("termination_code", "aea1e100bcc7dcd2", "code"),
    ),
)

# The entries of compiled.step_params and compiled.scenario_spec: (name, comment).
PARAM_NAMES = (
    ("control_dt", ""),
    ("n_substeps", ""),
    ("contact_radius", ""),
    ("contact_gain", ""),
    ("max_robot_speed", ""),
    ("action_penalty", ""),
    ("penetration_penalty", ""),
    ("term_scale", "-termination_penalty * command_bounds.speed"),
    ("radius2", "contact_radius ** 2"),
    ("sep2", "max_separation ** 2"),
    ("speed2", "max_object_speed ** 2"),
    ("tracking_tolerance", ""),
    ("lost_contact_steps", "-1: the rule is off (lost_contact_seconds=None)"),
    ("episode_steps", ""),
)
SCENARIO_NAMES = (
    ("has_speed_limits", 'the action stage "speed_limits" (sim.episode_speed_scale)'),
    ("delay_line", 'action_delay[1] with the stage "delay" on (sim.action_history), else 0'),
    ("has_failure", 'the stage "failure" (sim.episode_failure)'),
    ("has_contact_gain", 'the episode parameter "contact_gain" (one gain per copy)'),
    ("object_drag", ""),
    ("has_force", "the external force (sim.episode_force_amplitude, sim.episode_force_phase)"),
    ("position_noise", "the sensors' standard deviations by their knobs (0: off)"),
    ("velocity_noise", ""),
    ("omega", "2 pi / disturbance_period"),
    ("parameter_uniforms", "the hidden parameters' uniforms per reset (after the world's)"),
    ("observe_last_actions", "the observation options (config fields): the blocks of each"),
    ("observe_robot_velocity", ""),
)
STATE_ARRAYS = (
    "robot_pos",
    "object_pos",
    "object_vel",
    "time",
    "steps",
    "lost_steps",
    "command_params",
    "command_vel",
    "command_acc",
)
OUTPUT_ARRAYS = ("obs", "reward", "terms", "err", "pen", "code", "terminated", "truncated")
# The sim's arrays (the drawn episode parameters are ``episode_<name>``, named apart from the
# config's values; the delay line ``action_history``), in the kernels' argument order.
SCENARIO_ARRAYS = (
    "episode_contact_gain",
    "episode_speed_scale",
    "episode_action_delay",
    "action_history",
    "episode_failure",
    "episode_force_amplitude",
    "episode_force_phase",
    "episode_noise_key",
    "last_actions",
    "robot_vel",
)

# The world as the observation rules read it: accessor -> (state array, per robot).
_ACCESSORS = {
    "ROBOT_POS": ("robot_pos", True),
    "OBJECT_POS": ("object_pos", False),
    "OBJECT_VEL": ("object_vel", False),
    "COMMAND_VEL": ("command_vel", False),
    "COMMAND_ACC": ("command_acc", False),
    "ROBOT_VEL": ("robot_vel", True),
    "LAST_ACTION": ("last_actions", True),
}


# ---------------------------------------------------------------------------- fingerprints
# Fields of a declaration entry that are documentation or host-side only (not the kernel's).
_DOC_FIELDS = {
    "unit",
    "meaning",
    "formula",
    "rule",
    "bound",
    "others_name",
    "description",
    "bounds",
}


def fingerprint(entry) -> str | None:
    """A hash of what a declaration entry (an ``ObsField``, ``RewardTerm``, ...) computes:
    its name and data fields and the source of its callables (with the module-level functions
    of the same module they call), as tokens (comments, layout and documentation fields do
    not count). ``None`` where a callable's source cannot be read (then nothing is checked)."""
    parts = [type(entry).__name__]
    for field in dataclasses.fields(entry):
        if field.name in _DOC_FIELDS:
            continue
        value = getattr(entry, field.name)
        if value is None and field.default is None:
            continue  # unset, as before the field existed: the fingerprint stays
        if callable(value):
            source = _source(value, set())
            if source is None:
                return None
            parts.append(f"{field.name}={source}")
        else:
            parts.append(f"{field.name}={value!r}")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=16)
def _parsed(filename: str):
    """The file's text and its functions: Lambda nodes by first line, defs by name."""
    text = Path(filename).read_text()
    data = text.encode()
    starts = [0]  # byte offset of each line (the nodes' columns count UTF-8 bytes)
    for line in data.splitlines(keepends=True):
        starts.append(starts[-1] + len(line))
    lambdas, defs = {}, {}
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Lambda):
            lambdas.setdefault(node.lineno, []).append(node)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            defs.setdefault(node.name, []).append(node)
    return (data, starts), lambdas, defs


def _text(source, node) -> str:
    data, starts = source
    begin = starts[node.lineno - 1] + node.col_offset
    return data[begin : starts[node.end_lineno - 1] + node.end_col_offset].decode()


def _segment(source, node) -> str:
    segment = _text(source, node)
    body = getattr(node, "body", None)
    if (  # a def's docstring is documentation
        isinstance(body, list)
        and body
        and isinstance(body[0], ast.Expr)
        and isinstance(body[0].value, ast.Constant)
        and isinstance(body[0].value.value, str)
    ):
        segment = segment.replace(_text(source, body[0]), "", 1)
    return segment


def _tokens(text: str) -> str:
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT}
    skip |= {tokenize.DEDENT, tokenize.ENDMARKER}
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(text.strip() + "\n").readline):
        if tok.type not in skip:
            out.append(tok.string)
    return " ".join(out)


def _source(func, seen: set) -> str | None:
    code = getattr(func, "__code__", None)
    if code is None:  # a builtin or a callable object: its name
        return getattr(func, "__qualname__", type(func).__qualname__)
    try:
        text, lambdas, defs = _parsed(code.co_filename)
    except (OSError, SyntaxError, ValueError):
        return None
    line = code.co_firstlineno
    if func.__name__ == "<lambda>":
        nodes = lambdas.get(line, [])
    else:
        nodes = [
            n
            for n in defs.get(func.__name__, [])
            if line in (n.lineno, *(d.lineno for d in n.decorator_list))
        ]
    if not nodes:
        return None
    seen.add(code)
    parts = [_tokens(_segment(text, n)) for n in nodes]
    # The functions of the same module it calls (task.failed_rows for the failure stage).
    module = getattr(func, "__globals__", {})
    for node in nodes:
        for name in sorted({n.id for n in ast.walk(node) if isinstance(n, ast.Name)}):
            other = module.get(name)
            other_code = getattr(other, "__code__", None)
            if (
                other_code is not None
                and other_code not in seen
                and other_code.co_filename == code.co_filename
            ):
                source = _source(other, seen)
                if source is None:
                    return None
                parts.append(source)
    return " | ".join(parts)


_KINDS = (
    ("observation", "observation field"),
    ("reward_terms", "reward term"),
    ("termination_rules", "termination rule"),
    ("action_stages", "action stage"),
    ("sensors", "sensor"),
    ("info_fields", "info field"),
)


def _entry_name(entry) -> str:
    return getattr(entry, "name", None) or entry.state  # a SensorNoise is named by its state


def pairs(decl, rules: KernelRules = RULES) -> dict[str, list]:
    """Each kind's ``(declaration entry, kernel rule)`` pairs in the declaration's order;
    ``ValueError`` naming the entry that has no rule."""
    out = {}
    for kind, label in _KINDS:
        by_name = {r.name: r for r in getattr(rules, kind)}
        out[kind] = []
        for entry in getattr(decl, kind):
            rule = by_name.get(_entry_name(entry))
            if rule is None:
                raise ValueError(
                    f"the {label} {_entry_name(entry)!r} of the declaration has no kernel rule "
                    f"(add one to cotransport_env.kernel_rules.RULES.{kind})"
                )
            out[kind].append((entry, rule))
    return out


def stale_rules(decl, rules: KernelRules = RULES) -> list[str]:
    """The rules whose recorded fingerprint is not the declaration entry's, as
    ``"kind name: recorded -> now"`` lines."""
    out = []
    for kind, found in pairs(decl, rules).items():
        for entry, rule in found:
            now = fingerprint(entry)
            if now is not None and now != rule.numpy:
                out.append(f"{kind} {rule.name!r}: kernel rule {rule.numpy} -> numpy {now}")
    return out


# ---------------------------------------------------------------------------- rendering
def _terms(count_nd: int, count_d: int) -> str:
    parts = []
    if count_nd:
        parts.append("nd" if count_nd == 1 else f"{count_nd} * nd")
    if count_d:
        parts.append("d" if count_d == 1 else f"{count_d} * d")
    return " + ".join(parts) or "0"


def _plus(offset: str, index: str) -> str:
    return index if offset == "0" else f"{offset} + {index}"


def _index(args: list[str], per_robot: bool) -> str:
    def atom(x):
        return x if re.fullmatch(r"\w+", x) else f"({x})"

    return f"{atom(args[0])} * d + {atom(args[1])}" if per_robot else args[0]


def _split_args(text: str) -> list[str]:
    return [a.strip() for a in text.split(",")]


class _Context:
    """How a kernel reads the world and where it writes an observation row: ``row`` (the
    obs row), ``step`` (the noise's step), ``sensed``/``z`` (``{}`` -> a buffer entry) or
    ``None`` for a kernel without sensors."""

    def __init__(self, row, step=None, sensed=None, z=None):
        self.row, self.step, self.sensed, self.z = row, step, sensed, z


def _accessor_sub(
    expr: str, ctx: _Context, sensor_offsets: dict[str, str], names=None, k=None
) -> str:
    """``expr`` with its accessors replaced by the kernel's reads: the sensed buffer for a
    sensor's state where ``ctx`` has one, else the state arrays; ``names`` maps an accessor
    of axis ``k`` to a local of the kernel that holds it, ``k`` (an int) fixes the axis."""
    names = names or {}

    def sub(match):
        name, args = match.group(1), _split_args(match.group(2))
        state, per_robot = _ACCESSORS[name]
        if args[-1] == "k" and name in names:
            return names[name]
        if k is not None:
            args = [str(k) if a == "k" else a for a in args]
        if ctx.sensed is not None and state in sensor_offsets:
            return ctx.sensed.format(_plus(sensor_offsets[state], _index(args, per_robot)))
        return f"{state}[b, {', '.join(args)}]"

    pattern = r"\b(" + "|".join(_ACCESSORS) + r")\(([^()]*)\)"
    out = re.sub(pattern, sub, expr)
    if re.search(r"\b[A-Z_]{4,}\(", out):
        raise ValueError(f"unknown accessor in kernel rule {expr!r} (known: {sorted(_ACCESSORS)})")
    return out


def _sensors_info(sensors) -> tuple[list, dict[str, str], str, str]:
    """(sensors as (stream, state, per_robot, sigma variable), offsets of each state in the
    sensed buffer, the buffer's size, the noise buffer's size)."""
    info, offsets, n_nd, n_d = [], {}, 0, 0
    for stream, (entry, _) in enumerate(sensors):
        if entry.state not in dict(_ACCESSORS.values()):
            raise ValueError(f"sensor state {entry.state!r} is not one the kernels read")
        per_robot = dict(_ACCESSORS.values())[entry.state]
        offsets[entry.state] = _terms(n_nd, n_d)
        n_nd, n_d = n_nd + per_robot, n_d + (not per_robot)
        info.append((stream, entry, per_robot, f"sigma_{entry.state}"))
    z_size = "nd + 1" if n_nd else ("d + 1" if n_d else "1")
    return info, offsets, _terms(n_nd, n_d), z_size


def _loop(per_robot: bool, body: list[str]) -> list[str]:
    if per_robot:
        return ["for i in range(n):", "    for k in range(d):", *("        " + s for s in body)]
    return ["for k in range(d):", *("    " + s for s in body)]


def _observation_lines(found, sensors, ctx: _Context) -> list[str]:
    info, offsets, _, _ = _sensors_info(sensors)
    lines = []
    if ctx.sensed is not None and info:
        lines.append("# The sensed state (sim._Sensed): each sensor's array plus its sigma times")
        lines.append("# task.sensor_normals of the copy's key, the step and the sensor's stream.")
        for stream, entry, per_robot, sigma in info:
            size = "nd" if per_robot else "d"
            index = "i * d + k" if per_robot else "k"
            true = f"{entry.state}[b, i, k]" if per_robot else f"{entry.state}[b, k]"
            slot = ctx.sensed.format(_plus(offsets[entry.state], index))
            lines += [
                f"if {sigma} > 0.0:  # stream {stream}: {entry.state} + {entry.knob} * z",
                f"    base = _noise_base(noise_key[b], {ctx.step}, {stream})",
                f"    pairs = ({size} + 1) // 2",
                "    for p in range(pairs):",
                "        zc, zs = _normal_pair(base, p, pairs)",
                f"        {ctx.z.format('p')} = zc",
                f"        {ctx.z.format('pairs + p')} = zs",
                *("    " + s for s in _loop(per_robot, [f"{slot} = {true} + {sigma} * {ctx.z.format(index)}"])),
                "else:",
                *("    " + s for s in _loop(per_robot, [f"{slot} = {true}"])),
            ]  # fmt: skip
    lines.append("# The observation row, task.OBSERVATION's fields in layout order.")
    fixed, options = _split_options(found)
    n_nd = n_d = 0
    pending: list[str] = []
    for entry, rule in fixed:
        offset = _terms(n_nd, n_d)
        expr = _accessor_sub(rule.code, ctx, offsets)
        if entry.per_robot:
            if pending:
                lines += _loop(False, pending)
                pending = []
            lines += _loop(True, [f"obs[{ctx.row}, {_plus(offset, 'i * d + k')}] = {expr}"])
            n_nd += 1
        else:
            pending.append(f"obs[{ctx.row}, {_plus(offset, 'k')}] = {expr}  # {entry.name}")
            n_d += 1
    if pending:
        lines += _loop(False, pending)
    if options and ctx.step is not None:
        lines += _option_lines(options, ctx, offsets, _terms(n_nd, n_d))
    return lines


def _split_options(found) -> tuple[list, list]:
    """The fields without an option and those with one (the observation options), which
    the layout puts after the others (``task.active_fields``; the kernels write them at
    offsets known at run time)."""
    fixed = [(e, r) for e, r in found if e.option is None]
    options = [(e, r) for e, r in found if e.option is not None]
    return fixed, options


def _count_var(entry) -> str:
    return _var("c_", entry.name)


def _option_lines(options, ctx: _Context, offsets: dict[str, str], base: str) -> list[str]:
    """The observation options' fields after the fixed ones: each ``c_<name>`` blocks
    (:func:`_option_counts`), block ``r`` of an int option reading its accessors' ``r``."""
    lines = [
        "# The observation options' fields (task.active_fields), after the fixed ones.",
        f"ot = {base}",
    ]
    for entry, rule in options:
        size = "nd" if entry.per_robot else "d"
        index = "i * d + k" if entry.per_robot else "k"
        expr = _accessor_sub(rule.code, ctx, offsets)
        body = _loop(entry.per_robot, [f"obs[{ctx.row}, ot + {index}] = {expr}"])
        # A field whose rule reads no block ``r`` (a bool option) is one block or none.
        blocks = re.search(r"\br\b", rule.code)
        head = f"for r in range({_count_var(entry)}):" if blocks else f"if {_count_var(entry)} > 0:"
        lines += [f"{head}  # {entry.name}", *("    " + s for s in body), f"    ot += {size}"]
    return lines


def _option_counts(options) -> list[str]:
    """``c_<name> = `` the blocks of each option field, from the scenario spec."""
    return [f"{_count_var(e)} = int(scenario[S_{e.option.upper()}])" for e, _ in options]


def _option_size(options) -> str:
    parts = [f"{_count_var(e)} * {'nd' if e.per_robot else 'd'}" for e, _ in options]
    return " + ".join(parts) or "0"


# The nominal step's locals of axis k in its loop over axes (what the old hand-written kernel
# read): the object velocity, the command and its derivative.
_STEP_LOCALS = {"OBJECT_VEL": "vo", "COMMAND_VEL": "vc", "COMMAND_ACC": "buf[odv + k]"}


def _fused_observation(found, part) -> list[str]:
    """The observation of the nominal step (no sensors), written inside its own loops
    (``_observation_lines``' separate loops made it 5% slower: the fields then read back the
    arrays the step had just written): ``part`` an int ``c``: the per-robot fields' axis ``c``
    beside the step's ``x<c> = robot_pos[b, i, c] - object_pos[b, c]``; ``"vector"``: the other
    fields in its loop over axes ``k``, reading its locals."""
    ctx, lines, n_nd, n_d = _Context("b"), [], 0, 0
    for entry, rule in _split_options(found)[0]:  # the nominal kernel observes no option
        offset = _terms(n_nd, n_d)
        if entry.per_robot:
            if part != "vector":
                index = "i * d" + (f" + {part}" if part else "")
                expr = _accessor_sub(rule.code, ctx, {}, k=part)
                lines.append(f"obs[b, {_plus(offset, index)}] = {expr}  # {entry.name}")
            n_nd += 1
        else:
            if part == "vector":
                expr = _accessor_sub(rule.code, ctx, {}, names=_STEP_LOCALS)
                lines.append(f"obs[b, {_plus(offset, 'k')}] = {expr}  # {entry.name}")
            n_d += 1
    return lines


def _indent(text: str) -> list[str]:
    return text.splitlines()


def _var(prefix: str, name: str) -> str:
    return prefix + re.sub(r"\W", "_", name.removeprefix("reward_"))


def _termination_lines(found) -> list[str]:
    if not found:
        return ["ended = False", "rc = 0"]
    names = [_var("f_", rule.name) for _, rule in found]
    lines = [f"{v} = {rule.code}" for v, (_, rule) in zip(names, found, strict=True)]
    lines += [f"ended = {' or '.join(names)}", "rc = 0"]
    for k, v in enumerate(names):
        lines += [f"{'if' if k == 0 else 'elif'} {v}:", f"    rc = {k + 1}"]
    return lines


def _reward_lines(found) -> list[str]:
    names = [_var("r_", rule.name) for _, rule in found]
    lines = []
    for v, (_, rule) in zip(names, found, strict=True):
        lines.append(f"# {rule.name}")
        lines += _indent(rule.code.replace("{r}", v))
    lines += [f"terms[b, {k}] = {v}" for k, v in enumerate(names)]
    lines.append(f"reward[b] = {' + '.join(names) or '0.0'}")
    return lines


_PAIRWISE = """\
top = 1
nv = 0
while top > 0:
    top -= 1
    ep = 3 * top
    s0 = int(STACK[ep])
    m = int(STACK[ep + 1])
    if STACK[ep + 2] == 1.0:
        nv -= 1
        VALS[nv - 1] = VALS[nv - 1] + VALS[nv]
    elif m < 8:
        res = 0.0
        for i in range(s0, s0 + m):
            res += X[i]
        VALS[nv] = res
        nv += 1
    elif m <= 128:  # eight accumulators, as numpy's pairwise_sum
        r0 = X[s0]
        r1 = X[s0 + 1]
        r2 = X[s0 + 2]
        r3 = X[s0 + 3]
        r4 = X[s0 + 4]
        r5 = X[s0 + 5]
        r6 = X[s0 + 6]
        r7 = X[s0 + 7]
        i = s0 + 8
        stop = s0 + m - m % 8
        while i < stop:
            r0 += X[i]
            r1 += X[i + 1]
            r2 += X[i + 2]
            r3 += X[i + 3]
            r4 += X[i + 4]
            r5 += X[i + 5]
            r6 += X[i + 6]
            r7 += X[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < s0 + m:
            res += X[i]
            i += 1
        VALS[nv] = res
        nv += 1
    else:  # longer runs: two halves, a multiple of 8 first
        m2 = m // 2
        m2 -= m2 % 8
        STACK[ep + 2] = 1.0  # after both halves: add them
        STACK[ep + 3] = s0 + m2  # right half, summed second
        STACK[ep + 4] = m - m2
        STACK[ep + 5] = 0.0
        STACK[ep + 6] = s0  # left half, summed first
        STACK[ep + 7] = m2
        STACK[ep + 8] = 0.0
        top += 3"""


def _pairwise_lines(stack: str, vals: str, x: str) -> list[str]:
    """numpy's pairwise summation, written once: the run ``(start, length, 0)`` on top of
    the stack is summed into ``vals[0]``."""
    text = _PAIRWISE
    for name, fmt in (("STACK", stack), ("VALS", vals), ("X", x)):
        text = re.sub(rf"\b{name}\[([^\[\]]*)\]", lambda m, f=fmt: f.format(m.group(1)), text)
    return text.splitlines()


def _call_lines(scenario: bool) -> list[str]:
    names = [f"sim.{a}," for a in STATE_ARRAYS]
    names += ["actions,", "params,", "kind,", "consts,", *(f"out.{a}," for a in OUTPUT_ARRAYS)]
    if scenario:
        names += [*(f"sim.{a}," for a in SCENARIO_ARRAYS), "sim._scenario,"]
    return names


def _tuple_literal(items) -> str:
    if not items:
        return "()"
    return "(\n" + "".join(f"    {item!r},\n" for item in items) + ")"


def _names_table(var: str, prefix: str, names) -> str:
    lines = [f"{var} = ("]
    for name, comment in names:
        lines.append(f"    {name!r},{'  # ' + comment if comment else ''}")
    lines.append(")")
    lines.append("(")
    lines += [f"    {prefix}{name.upper()}," for name, _ in names]
    lines.append(f") = range(len({var}))")
    return "\n".join(lines)


def _option_shape_check(entry, rule) -> str:
    """The kernels' shape check of the state array an option field's rule reads: ``(nb, c,
    n, d)`` for one with blocks (``r``: an int option), ``(nb, n, d)`` otherwise (``d`` for a
    field that is not per robot)."""
    names = set(re.findall(r"\b(" + "|".join(_ACCESSORS) + r")\(", rule.code))
    if len(names) != 1:
        raise ValueError(
            f"the option field {entry.name!r} must read one state array, got {rule.code!r}"
        )
    state, _ = _ACCESSORS[names.pop()]
    blocks = (_count_var(entry),) if re.search(r"\br\b", rule.code) else ()
    axes = ("n", "d") if entry.per_robot else ("d",)
    return f"{state}.shape != ({', '.join(('nb', *blocks, *axes))})"


def _blocks(decl, rules: KernelRules) -> dict:
    found = pairs(decl, rules)
    stale = stale_rules(decl, rules)
    if stale:
        raise ValueError(
            "kernel rules out of date with the declaration (bring each rule's code in line "
            "with its numpy rule, then record the new fingerprint):\n  " + "\n  ".join(stale)
        )
    sensors = found["sensors"]
    info, _, sensed_size, z_size = _sensors_info(sensors)
    knobs = {name for name, _ in SCENARIO_NAMES}
    for _, entry, _, _ in info:
        if entry.knob not in knobs:
            raise ValueError(f"the sensor knob {entry.knob!r} is not an entry of SCENARIO_NAMES")
    obs = found["observation"]
    fixed, options = _split_options(obs)
    for e, _ in options:
        if e.option not in knobs:
            raise ValueError(
                f"the observation option {e.option!r} is not an entry of SCENARIO_NAMES"
            )
    n_nd = sum(e.per_robot for e, _ in fixed)
    stage_setup = [line for _, r in found["action_stages"] for line in _indent(r.setup)]
    stages = [line for _, r in found["action_stages"] for line in _indent(r.code)]
    terms = [_var("r_", r.name) for _, r in found["reward_terms"]]
    fingerprints = [
        (kind, rule.name, rule.numpy) for kind, items in found.items() for _, rule in items
    ]
    step_ctx = _Context("b", "st", "buf[o_sensed + {}]", "buf[o_z + {}]")
    return {
        "OBSERVATION_TABLE": _tuple_literal([(e.name, e.per_robot, e.option) for e, _ in obs]),
        "REWARD_TABLE": _tuple_literal([e.name for e, _ in found["reward_terms"]]),
        "TERMINATION_TABLE": _tuple_literal([e.name for e, _ in found["termination_rules"]]),
        "STAGE_TABLE": _tuple_literal([e.name for e, _ in found["action_stages"]]),
        "SENSOR_TABLE": _tuple_literal([(e.state, e.knob, e.option) for e, _ in sensors]),
        "INFO_TABLE": _tuple_literal([e.name for e, _ in found["info_fields"]]),
        "FINGERPRINT_TABLE": _tuple_literal(fingerprints),
        "STATE_ARRAYS": _tuple_literal(STATE_ARRAYS),
        "OUTPUT_ARRAYS": _tuple_literal(OUTPUT_ARRAYS),
        "SCENARIO_ARRAYS": _tuple_literal(SCENARIO_ARRAYS),
        "PARAM_TABLE": "#: The entries of ``compiled.step_params``, in order (index ``P_<NAME>``).\n"
        + _names_table("PARAM_NAMES", "P_", PARAM_NAMES)
        + "\nN_PARAMS = len(PARAM_NAMES)\n\n"
        + "#: The entries of ``compiled.scenario_spec``, in order (index ``S_<NAME>``): what the\n"
        + "#: scenario kernel evaluates of the task's scenarios; ``has_*`` entries are flags.\n"
        + _names_table("SCENARIO_NAMES", "S_", SCENARIO_NAMES)
        + "\nN_SCENARIO = len(SCENARIO_NAMES)",
        "OBS_SIZE": _terms(n_nd, len(fixed) - n_nd),
        "OPTION_COUNTS": _option_counts(options) or ["pass"],
        "OPTION_SIZE": _option_size(options),
        "OPTION_SHAPES": " or ".join(_option_shape_check(e, r) for e, r in options) or "False",
        "N_TERMS": str(len(terms)),
        "SENSOR_SIGMAS": [
            f"{s} = scenario[S_{e.knob.upper()}]"
            + (f" if scenario[S_{e.option.upper()}] != 0.0 else 0.0" if e.option else "")
            for _, e, _, s in info
        ],
        "NOISY": " or ".join(f"{s} > 0.0" for *_, s in info) or "False",
        "Z_SIZE": z_size,
        "SENSED_SIZE": sensed_size,
        "OBSERVE_ROW": _observation_lines(obs, sensors, _Context("b", "steps[b]", "sensed[{}]", "z[{}]")),
        "RESET_OBSERVATION": _observation_lines(obs, sensors, _Context("j", "steps[b]", "sensed[{}]", "z[{}]")),
        "STAGE_SETUP": stage_setup,
        "STAGES": stages or ["pass"],
        "TERMINATION": _termination_lines(found["termination_rules"]),
        "REWARD": _reward_lines(found["reward_terms"]),
        "INFO_TERMS": (", ".join(terms) + ("," if len(terms) == 1 else "")) or "_",
        "INFO_ENTRIES": [f"{e.name!r}: {r.code}," for e, r in found["info_fields"]]
        + [f"{e.name!r}: {v}," for (e, _), v in zip(found["reward_terms"], terms, strict=True)],
        "CALL_NOMINAL": _call_lines(False),
        "CALL_SCENARIO": _call_lines(True),
        "_STEP_OBSERVATION": {  # the nominal kernel writes the fields in its own loops
            False: [],
            True: _observation_lines(obs, sensors, step_ctx),
        },
        "_STEP_OBS_VECTOR": {False: _fused_observation(obs, "vector"), True: []},
        **{
            f"_STEP_OBS_ROBOT_{c}": {False: _fused_observation(obs, c), True: []}
            for c in range(3)
        },
        "_PAIRWISE_SUM": {
            "STEP": _pairwise_lines("buf[o_stack + {}]", "buf[o_vals + {}]", "buf[{}]"),
            "RESET": _pairwise_lines("stack[{}]", "vals[{}]", "x[{}]"),
        },
    }  # fmt: skip


def _sections(template: str) -> dict[str, list[str]]:
    out, name = {}, None
    for line in template.splitlines():
        m = re.fullmatch(r"#% section (\w+)", line.strip())
        if m:
            name = m.group(1)
            out[name] = []
        elif name is not None:
            out[name].append(line)
    return out


def _expand(lines: list[str], flags: dict[str, bool], blocks: dict) -> list[str]:
    out = []
    stack = []  # (kind, condition, active before, extra indent)
    active, extra = True, ""
    for line in lines:
        stripped = line.strip()
        m = re.fullmatch(r"#% (if|else|endif|wrap|endwrap)\s*(\w*)\s*(.*)", stripped)
        if m:
            word, flag, rest = m.groups()
            if word == "if":
                stack.append(("if", flags[flag], active, extra))
                active = active and flags[flag]
            elif word == "else":
                _, cond, before, _ = stack[-1]
                active = before and not cond
            elif word == "endif":
                _, _, active, extra = stack.pop()
            elif word == "wrap":
                stack.append(("wrap", flags[flag], active, extra))
                if flags[flag] and active:
                    out.append(extra + line[: len(line) - len(line.lstrip())] + rest)
                    extra = extra + "    "
            else:
                _, _, active, extra = stack.pop()
            continue
        if not active:
            continue
        indent = line[: len(line) - len(line.lstrip())]
        m = re.fullmatch(r"\{\{(\w+)\}\}", stripped)
        if m:
            value = blocks[m.group(1)]
            value = [value] if isinstance(value, str) else value
            out += [extra + indent + s if s else "" for s in value]
            continue
        line = re.sub(r"\{\{(\w+)\}\}", lambda mm: str(blocks[mm.group(1)]), line)
        out.append(extra + line if line else "")
    if stack:
        raise ValueError("kernel template: unclosed #% if/wrap")
    return out


def render(decl=None, rules: KernelRules = RULES, template: str | None = None) -> str:
    """The source of ``_kernels.py`` for ``decl`` (default ``task.builtin()``) and ``rules``:
    ``ValueError`` naming an entry without a rule, or a rule whose fingerprint is not its
    entry's."""
    if decl is None:
        from cotransport_env import task

        decl = task.builtin()
    template = TEMPLATE.read_text() if template is None else template
    blocks = _blocks(decl, rules)
    sections = _sections(template)
    out = _expand(sections["HEADER"], {}, {**blocks})
    for name, scenario in (("_control_step", False), ("_scenario_step", True)):
        step = {
            **blocks,
            "NAME": name,
            "LABEL": name.removeprefix("_"),
            "STEP_OBSERVATION": blocks["_STEP_OBSERVATION"][scenario],
            "STEP_OBS_VECTOR": blocks["_STEP_OBS_VECTOR"][scenario],
            **{f"STEP_OBS_ROBOT_{c}": blocks[f"_STEP_OBS_ROBOT_{c}"][scenario] for c in range(3)},
            "PAIRWISE_SUM": blocks["_PAIRWISE_SUM"]["STEP"],
        }
        out += _expand(sections["STEP"], {"SCENARIO": scenario}, step)
    out += _expand(
        sections["RESET"], {}, {**blocks, "PAIRWISE_SUM": blocks["_PAIRWISE_SUM"]["RESET"]}
    )
    out += _expand(sections["INFO"], {}, blocks)
    return "\n".join(line.rstrip() for line in out).rstrip() + "\n"


def main(argv=None) -> int:
    """``python -m cotransport_env.kernel_rules [--check | --fingerprints]``: write
    ``_kernels.py``; with ``--check`` exit 1 if it is not current; with ``--fingerprints``
    print each built-in entry's fingerprint beside the one its kernel rule records (what to
    record once the rule's code is in line). An unknown argument is a usage error (exit
    status 2) that writes nothing."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m cotransport_env.kernel_rules",
        description="Write the compiled kernels (cotransport_env/_kernels.py) from their "
        "template and the kernel rules.",
    )
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--check", action="store_true", help="exit 1 if _kernels.py is stale")
    what.add_argument(
        "--fingerprints", action="store_true", help="print the rules' recorded fingerprints"
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.fingerprints:
        from cotransport_env import task

        for kind, found in pairs(task.builtin()).items():
            for entry, rule in found:
                now = fingerprint(entry)
                mark = "" if now == rule.numpy else "  <- changed"
                print(f"{kind:18} {rule.name:22} recorded {rule.numpy} now {now}{mark}")
        return 0
    text = render()
    if args.check:
        current = GENERATED.read_text() if GENERATED.exists() else ""
        print("current" if current == text else f"{GENERATED} is stale")
        return 0 if current == text else 1
    GENERATED.write_text(text)
    print(f"wrote {GENERATED}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
