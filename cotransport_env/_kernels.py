"""The numba kernels of :mod:`cotransport_env.compiled`, GENERATED: do not edit.

Made by ``python -m cotransport_env.kernel_rules`` from ``cotransport_env/kernel_template.py.in``
(the kernel bodies, written once for the nominal and the scenario step) and the kernel rules
of :mod:`cotransport_env.kernel_rules` (one per built-in observation field, reward term,
termination rule, action stage and sensor of :mod:`cotransport_env.task`, in the
declaration's order). ``tests/test_kernel_rules.py`` checks that this file is current; see
:mod:`cotransport_env.compiled` for what the kernels compute and how they are held to numpy.
"""

# fmt: off
import math

import numpy as np

from cotransport_env.task import _GOLDEN, _KEY_BITS, _M1, _M2

# ---------------------------------------------------------------------------- the layout
#: What the kernels were generated from (``task.builtin()`` then): the observation fields
#: ``(name, per_robot)`` in layout order, the reward terms (the columns of ``terms``), the
#: termination rules (code ``k`` is ``TERMINATION_REASONS[k - 1]``), the action stages, the
#: sensors ``(state, knob)`` (stream ``s`` is ``SENSORS[s]``) and the info fields.
OBSERVATION = (
    ('robot_rel_pos', True, None),
    ('object_vel', False, None),
    ('command_vel', False, None),
    ('command_acc', False, None),
    ('tracking_error', False, None),
    ('last_action', True, 'observe_last_actions'),
    ('robot_vel', True, 'observe_robot_velocity'),
)
REWARD_TERMS = (
    'reward_tracking',
    'reward_action',
    'reward_penetration',
    'reward_termination',
)
TERMINATION_REASONS = (
    'separation',
    'object_speed',
    'lost_contact',
)
ACTION_STAGES = (
    'speed_limits',
    'delay',
    'failure',
)
SENSORS = (
    ('robot_pos', 'position_noise', None),
    ('object_vel', 'velocity_noise', None),
    ('robot_vel', 'velocity_noise', 'observe_robot_velocity'),
)
INFO_FIELDS = (
    'tracking_error',
    'object_position',
    'object_velocity',
    'command_velocity',
    'command_acceleration',
    'penetration',
    'time',
    'termination_reason',
    'termination_code',
)
#: ``(kind, name, fingerprint)`` of each declaration entry the kernels implement
#: (:func:`cotransport_env.kernel_rules.fingerprint` of the numpy rule at generation).
FINGERPRINTS = (
    ('observation', 'robot_rel_pos', 'e1750bb018429e1a'),
    ('observation', 'object_vel', 'ff152fac3bf765d4'),
    ('observation', 'command_vel', '8460f2aab8fc148e'),
    ('observation', 'command_acc', '1fd3476085b13e4a'),
    ('observation', 'tracking_error', '8501c1f7beb7b6bb'),
    ('observation', 'last_action', '17b81307d0e28f8d'),
    ('observation', 'robot_vel', '7dbc18f07213a88c'),
    ('reward_terms', 'reward_tracking', '49df73a00468dbf5'),
    ('reward_terms', 'reward_action', '31757170d924a2b8'),
    ('reward_terms', 'reward_penetration', 'f6a060ac777376fa'),
    ('reward_terms', 'reward_termination', '2427336fd6cc5faf'),
    ('termination_rules', 'separation', '41bef34ae1be4983'),
    ('termination_rules', 'object_speed', 'f666538231c844ba'),
    ('termination_rules', 'lost_contact', '26ea7f5d8668b59e'),
    ('action_stages', 'speed_limits', '4ace3e5be96b7dc6'),
    ('action_stages', 'delay', 'e48239b0a1dbca05'),
    ('action_stages', 'failure', 'bd16d898bcd86f09'),
    ('sensors', 'robot_pos', '8ba1377a6eb1a338'),
    ('sensors', 'object_vel', '76ba2e1f45c12f57'),
    ('sensors', 'robot_vel', '81a8ea91f697db38'),
    ('info_fields', 'tracking_error', '2584175d1c047876'),
    ('info_fields', 'object_position', '5796ed2f6ff1873f'),
    ('info_fields', 'object_velocity', 'eeeda95edbce789a'),
    ('info_fields', 'command_velocity', 'fca93b339438395e'),
    ('info_fields', 'command_acceleration', 'c908cfe9ccc8d225'),
    ('info_fields', 'penetration', '9258f0b36dbc8639'),
    ('info_fields', 'time', '060f5c956ae1e6f4'),
    ('info_fields', 'termination_reason', '15c05cb49916b108'),
    ('info_fields', 'termination_code', 'aea1e100bcc7dcd2'),
)

#: The kernels' array arguments: the sim's state (in place), the step's outputs (written) and
#: the scenario's arrays (``scenario_step`` only), each in the order the kernels take them.
STATE_ARRAYS = (
    'robot_pos',
    'object_pos',
    'object_vel',
    'time',
    'steps',
    'lost_steps',
    'command_params',
    'command_vel',
    'command_acc',
)
OUTPUT_ARRAYS = (
    'obs',
    'reward',
    'terms',
    'err',
    'pen',
    'code',
    'terminated',
    'truncated',
)
SCENARIO_ARRAYS = (
    'episode_contact_gain',
    'episode_speed_scale',
    'episode_action_delay',
    'action_history',
    'episode_failure',
    'episode_force_amplitude',
    'episode_force_phase',
    'episode_noise_key',
    'last_actions',
    'robot_vel',
)

#: The entries of ``compiled.step_params``, in order (index ``P_<NAME>``).
PARAM_NAMES = (
    'control_dt',
    'n_substeps',
    'contact_radius',
    'contact_gain',
    'max_robot_speed',
    'action_penalty',
    'penetration_penalty',
    'term_scale',  # -termination_penalty * command_bounds.speed
    'radius2',  # contact_radius ** 2
    'sep2',  # max_separation ** 2
    'speed2',  # max_object_speed ** 2
    'tracking_tolerance',
    'lost_contact_steps',  # -1: the rule is off (lost_contact_seconds=None)
    'episode_steps',
)
(
    P_CONTROL_DT,
    P_N_SUBSTEPS,
    P_CONTACT_RADIUS,
    P_CONTACT_GAIN,
    P_MAX_ROBOT_SPEED,
    P_ACTION_PENALTY,
    P_PENETRATION_PENALTY,
    P_TERM_SCALE,
    P_RADIUS2,
    P_SEP2,
    P_SPEED2,
    P_TRACKING_TOLERANCE,
    P_LOST_CONTACT_STEPS,
    P_EPISODE_STEPS,
) = range(len(PARAM_NAMES))
N_PARAMS = len(PARAM_NAMES)

#: The entries of ``compiled.scenario_spec``, in order (index ``S_<NAME>``): what the
#: scenario kernel evaluates of the task's scenarios; ``has_*`` entries are flags.
SCENARIO_NAMES = (
    'has_speed_limits',  # the action stage "speed_limits" (sim.episode_speed_scale)
    'delay_line',  # action_delay[1] with the stage "delay" on (sim.action_history), else 0
    'has_failure',  # the stage "failure" (sim.episode_failure)
    'has_contact_gain',  # the episode parameter "contact_gain" (one gain per copy)
    'object_drag',
    'has_force',  # the external force (sim.episode_force_amplitude, sim.episode_force_phase)
    'position_noise',  # the sensors' standard deviations by their knobs (0: off)
    'velocity_noise',
    'omega',  # 2 pi / disturbance_period
    'parameter_uniforms',  # the hidden parameters' uniforms per reset (after the world's)
    'observe_last_actions',  # the observation options (config fields): the blocks of each
    'observe_robot_velocity',
)
(
    S_HAS_SPEED_LIMITS,
    S_DELAY_LINE,
    S_HAS_FAILURE,
    S_HAS_CONTACT_GAIN,
    S_OBJECT_DRAG,
    S_HAS_FORCE,
    S_POSITION_NOISE,
    S_VELOCITY_NOISE,
    S_OMEGA,
    S_PARAMETER_UNIFORMS,
    S_OBSERVE_LAST_ACTIONS,
    S_OBSERVE_ROBOT_VELOCITY,
) = range(len(SCENARIO_NAMES))
N_SCENARIO = len(SCENARIO_NAMES)

# Added to distances before dividing (dynamics._TINY).
_TINY = 1e-300
# Pairwise sums (numpy's np.add.reduce over a contiguous axis) run on an explicit stack of
# (start, length, op) triples; this bounds its depth (halving from 2**63 terms down to 128
# takes 56 splits, two entries each).
_STACK_ENTRIES = 130
_STACK_VALUES = 66
# Copies stepped side by side in the physics (see the step kernels).
_GROUP = 16


# ---------------------------------------------------------------------------- helpers
# Plain Python until compiled.load_kernels() compiles them (and rebinds these globals to
# their compiled dispatchers, so that the kernels' calls resolve to compiled code).
#
# Performance (default config, B = 1024):
# - the loop over copies calls no compiled function with array arguments and makes no array
#   views: numba increments and decrements an array's reference count (an atomic operation)
#   for each such call or view, even when the call is inlined; with helpers taking arrays
#   that was 40% of the time and made the kernel slower than numpy. The loop works on one
#   scratch buffer (allocated once per call) and views of it made once per call (a view
#   costs about 0.1 us: the scenario kernel's extra lanes are rows of the same views), and
#   the only helpers it calls take scalars (3x faster); what is shared between the kernels
#   (a rule, numpy's pairwise summation) is shared in the template, not by a call;
# - one copy's RK4 step is a chain of dependent square roots and divisions (latency-bound),
#   so the physics steps a group of copies side by side, the copy innermost, indexed by loop
#   variables only (negative-index wraparound checks then vanish and LLVM vectorises; 2x);
# - no recursion: numba's on-disk cache crashed (segfault) on a recursive helper;
# - two step kernels, not one with the scenario switched off: one body for both made the
#   nominal kernel's first compile 4x slower (numba inlining it into each entry point: 6.5 s
#   -> 27 s, measured), and calling it cost the single env 0.36 us a step.
HELPERS = (
    "_dot_short",
    "_param_size",
    "_check_kind",
    "_start_uniforms",
    "_command_uniforms",
    "_check_sampling",
    "_box_muller",
    "_pairwise_sum",
    "_mix",
    "_noise_base",
    "_normal_pair",
    "_check_scenario",
)


def _dot_short(x0, x1, x2, d):
    """``np.einsum("bd,bd->b")``'s sum of ``d <= 3`` products into a zeroed output: numpy's
    loop adds them in two lanes (even and odd terms), then the lanes."""
    if d == 1:
        return 0.0 + (x0 + 0.0)
    if d == 2:
        return 0.0 + (x0 + x1)
    return 0.0 + ((x0 + x2) + (x1 + 0.0))


def _param_size(kind, consts, d):
    if kind == 0:
        return 0
    if kind == 1:
        return d
    if kind == 2 or kind == 3:
        return 3 + 2 * d
    return 3 * int(consts[0]) * d


def _check_kind(kind, consts, d, n_params):
    if kind < 0 or kind > 4:
        raise ValueError("kind must be 0..4 (see command_spec)")
    if kind == 0 and consts.shape[0] < 2:
        raise ValueError("kind 0 (paper) needs consts [speed, angular_frequency]")
    if kind == 4 and (consts.shape[0] < 1 or consts[0] < 1.0):
        raise ValueError("kind 4 (random_smooth) needs consts [n_components]")
    if n_params != _param_size(kind, consts, d):
        raise ValueError("command_params has the wrong number of columns for this kind")


# The sensor noise of task.sensor_normals: SplitMix64's finaliser in wrapping uint64
# arithmetic (every operand uint64: numba types uint64 mixed with int64 as float64), then
# Box-Muller, one pair of normals at a time and on scalars only (see the note above).
_SHIFT11, _SHIFT27, _SHIFT30, _SHIFT31 = (np.uint64(s) for s in (11, 27, 30, 31))
_INV_KEY_BITS = 1.0 / _KEY_BITS
_TWO_PI = 2.0 * math.pi


def _mix(x):
    """task._mix (x uint64)."""
    x = x + _GOLDEN
    x = (x ^ (x >> _SHIFT30)) * _M1
    x = (x ^ (x >> _SHIFT27)) * _M2
    return x ^ (x >> _SHIFT31)


def _noise_base(key, step, stream):
    """task.sensor_normals' counter of a copy's key, step and stream, before its column
    offset ``j * _M1``."""
    return _mix(_mix(key ^ (np.uint64(stream) * _GOLDEN)) + np.uint64(step))


def _normal_pair(base, p, pairs):
    """Normals ``p`` and ``pairs + p`` of task.sensor_normals (of ``2 * pairs`` uniforms): the
    cosine and sine of Box-Muller's pair ``p``, truncated to ``[-3, 3]``."""
    bu = _mix(base + np.uint64(p) * _M1) >> _SHIFT11
    ba = _mix(base + np.uint64(pairs + p) * _M1) >> _SHIFT11
    u = (float(bu) + 0.5) * _INV_KEY_BITS
    a = (float(ba) + 0.5) * _INV_KEY_BITS
    r = math.sqrt(-2.0 * math.log(u))
    th = _TWO_PI * a
    zc = r * math.cos(th)
    zs = r * math.sin(th)
    if zc > 3.0:  # np.clip(z, -3.0, 3.0)
        zc = 3.0
    elif zc < -3.0:
        zc = -3.0
    if zs > 3.0:
        zs = 3.0
    elif zs < -3.0:
        zs = -3.0
    return zc, zs


def _check_scenario(scenario):
    if scenario.shape[0] < N_SCENARIO:
        raise ValueError("scenario must have the entries of scenario_spec")


def _observe(
    robot_pos,
    object_pos,
    object_vel,
    command_vel,
    command_acc,
    steps,
    noise_key,
    last_actions,
    robot_vel,
    scenario,
    obs,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    _check_scenario(scenario)
    c_last_action = int(scenario[S_OBSERVE_LAST_ACTIONS])
    c_robot_vel = int(scenario[S_OBSERVE_ROBOT_VELOCITY])
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or steps.shape[0] != nb
        or obs.shape != (nb, nd + 4 * d + c_last_action * nd + c_robot_vel * nd)
        or last_actions.shape != (nb, c_last_action, n, d) or robot_vel.shape != (nb, n, d)
    ):
        raise ValueError("observe: inconsistent array shapes")
    sigma_robot_pos = scenario[S_POSITION_NOISE]
    sigma_object_vel = scenario[S_VELOCITY_NOISE]
    sigma_robot_vel = scenario[S_VELOCITY_NOISE] if scenario[S_OBSERVE_ROBOT_VELOCITY] != 0.0 else 0.0
    if (sigma_robot_pos > 0.0 or sigma_object_vel > 0.0 or sigma_robot_vel > 0.0) and noise_key.shape[0] != nb:
        raise ValueError("observe: inconsistent array shapes")
    z = np.empty(nd + 1)
    sensed = np.empty(2 * nd + d)
    for b in range(nb):
        # The sensed state (sim._Sensed): each sensor's array plus its sigma times
        # task.sensor_normals of the copy's key, the step and the sensor's stream.
        if sigma_robot_pos > 0.0:  # stream 0: robot_pos + position_noise * z
            base = _noise_base(noise_key[b], steps[b], 0)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    sensed[i * d + k] = robot_pos[b, i, k] + sigma_robot_pos * z[i * d + k]
        else:
            for i in range(n):
                for k in range(d):
                    sensed[i * d + k] = robot_pos[b, i, k]
        if sigma_object_vel > 0.0:  # stream 1: object_vel + velocity_noise * z
            base = _noise_base(noise_key[b], steps[b], 1)
            pairs = (d + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for k in range(d):
                sensed[nd + k] = object_vel[b, k] + sigma_object_vel * z[k]
        else:
            for k in range(d):
                sensed[nd + k] = object_vel[b, k]
        if sigma_robot_vel > 0.0:  # stream 2: robot_vel + velocity_noise * z
            base = _noise_base(noise_key[b], steps[b], 2)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    sensed[nd + d + i * d + k] = robot_vel[b, i, k] + sigma_robot_vel * z[i * d + k]
        else:
            for i in range(n):
                for k in range(d):
                    sensed[nd + d + i * d + k] = robot_vel[b, i, k]
        # The observation row, task.OBSERVATION's fields in layout order.
        for i in range(n):
            for k in range(d):
                obs[b, i * d + k] = sensed[i * d + k] - object_pos[b, k]
        for k in range(d):
            obs[b, nd + k] = sensed[nd + k]  # object_vel
            obs[b, nd + d + k] = command_vel[b, k]  # command_vel
            obs[b, nd + 2 * d + k] = command_acc[b, k]  # command_acc
            obs[b, nd + 3 * d + k] = sensed[nd + k] - command_vel[b, k]  # tracking_error
        # The observation options' fields (task.active_fields), after the fixed ones.
        ot = nd + 4 * d
        for r in range(c_last_action):  # last_action
            for i in range(n):
                for k in range(d):
                    obs[b, ot + i * d + k] = last_actions[b, r, i, k]
            ot += nd
        if c_robot_vel > 0:  # robot_vel
            for i in range(n):
                for k in range(d):
                    obs[b, ot + i * d + k] = sensed[nd + d + i * d + k]
            ot += nd


def _control_step(
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    action,
    params,
    kind,
    consts,
    obs,
    reward,
    terms,
    err,
    pen,
    code,
    terminated,
    truncated,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    n_opt = 0
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or action.shape != (nb, nd)
        or obs.shape != (nb, nd + 4 * d + n_opt)
        or reward.shape[0] != nb
        or terms.shape != (nb, 4)
        or err.shape[0] != nb
        or pen.shape != (nb, n)
        or code.shape[0] != nb
        or terminated.shape[0] != nb
        or truncated.shape[0] != nb
    ):
        raise ValueError("control_step: inconsistent array shapes")
    if params.shape[0] < N_PARAMS:
        raise ValueError("control_step: params must have the entries of step_params")
    _check_kind(kind, consts, d, command_params.shape[1])

    # Nothing moves if an action is not finite (or a hidden parameter is out of range).
    for b in range(nb):
        for j in range(nd):
            if not math.isfinite(action[b, j]):
                return b

    dt = params[P_CONTROL_DT]
    n_sub = int(params[P_N_SUBSTEPS])
    radius = params[P_CONTACT_RADIUS]
    neg_gain = -params[P_CONTACT_GAIN]
    vmax = params[P_MAX_ROBOT_SPEED]
    w_action = params[P_ACTION_PENALTY]
    w_pen = params[P_PENETRATION_PENALTY]
    term_scale = params[P_TERM_SCALE]
    radius2 = params[P_RADIUS2]
    sep2 = params[P_SEP2]
    speed2_max = params[P_SPEED2]
    tolerance = params[P_TRACKING_TOLERANCE]
    lost_limit = int(params[P_LOST_CONTACT_STEPS])
    episode_steps = int(params[P_EPISODE_STEPS])
    # dynamics.step_zoh's constants (and _step_rk4's h / 6).
    h = dt / n_sub
    half = 0.5 * h
    c3 = half * half
    c4 = half * h
    cp = h * h / 6.0
    cv = h / 6.0
    lanes = nb == 1  # numpy's sum over robots at B = 1 (see compiled's docstring)
    nc = int(consts[0]) if kind == 4 else 0
    sqrt_half = math.sqrt(0.5)
    sqrt2 = math.sqrt(2.0)

    # Copies are stepped in groups of up to _GROUP: the physics runs with the copies of a
    # group innermost (independent chains of square roots and divisions side by side, which
    # LLVM also vectorises), everything else copy by copy. One scratch buffer: "lanes"
    # blocks have a last axis of _GROUP (one entry per copy of the group), the others are
    # flat at offsets o_*.
    gs = _GROUP
    o_q = 0  # q, q_mid, q_end, q_end - a2 c4: lanes (4, n, d)
    o_vel = o_q + 4 * nd * gs  # robot velocities: lanes (n, d)
    o_coef = o_vel + nd * gs  # lanes (n)
    o_a = o_coef + n * gs  # a1..a4: lanes (4, d)
    o_p = o_a + 4 * d * gs  # p, v, dp: lanes (3, d)
    o_vc = o_p + 3 * d * gs  # per copy of the group: v_c (d), dv_c (d)
    o_dvc = o_vc + d * gs
    o_asq = o_dvc + d * gs  # per copy: action squares (nd)
    o_cmd = o_asq + nd * gs  # per copy: random_smooth terms, v_c,k at 2k nc, dv_c,k at (2k+1) nc
    o_pen = o_cmd + 2 * d * nc * gs  # the copy's penetrations (n)
    o_jobs = o_pen + n  # (start, length, stride per copy of the group) of each sum
    o_sums = o_jobs + 3 * (2 + 2 * d)
    o_stack = o_sums + 2 + 2 * d
    o_vals = o_stack + 3 * _STACK_ENTRIES
    buf = np.empty(o_vals + _STACK_VALUES)
    # Views of the lanes blocks, indexed by loop variables only (which lets LLVM drop the
    # negative-index checks and keep the copies' loops tight).
    qq = buf[o_q : o_q + 4 * nd * gs].reshape((4, n, d, gs))
    vel = buf[o_vel : o_vel + nd * gs].reshape((n, d, gs))
    coef = buf[o_coef : o_coef + n * gs].reshape((n, gs))
    acc = buf[o_a : o_a + 4 * d * gs].reshape((4, d, gs))
    pv = buf[o_p : o_p + 3 * d * gs].reshape((3, d, gs))
    # The sums each copy needs: the action mean, the penetration sum, random_smooth's.
    n_jobs = 0
    j_action = -1
    j_pen = -1
    if w_action != 0.0:
        j_action = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_asq
        buf[o_jobs + 3 * n_jobs + 1] = nd
        buf[o_jobs + 3 * n_jobs + 2] = nd
        n_jobs += 1
    if w_pen != 0.0:
        j_pen = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_pen
        buf[o_jobs + 3 * n_jobs + 1] = n
        buf[o_jobs + 3 * n_jobs + 2] = 0
        n_jobs += 1
    j_cmd = n_jobs
    if kind == 4:
        for k in range(2 * d):
            buf[o_jobs + 3 * n_jobs] = o_cmd + k * nc
            buf[o_jobs + 3 * n_jobs + 1] = nc
            buf[o_jobs + 3 * n_jobs + 2] = 2 * d * nc
            n_jobs += 1

    for b0 in range(0, nb, gs):
        ng = min(gs, nb - b0)
        for g in range(ng):
            b = b0 + g
            # Action: clipped, scaled, squared (for (a * a).mean(axis=1)).
            for i in range(n):
                for k in range(d):
                    j = i * d + k
                    a = action[b, j]
                    if a > 1.0:
                        a = 1.0
                    elif a < -1.0:
                        a = -1.0
                    v = a * vmax
                    buf[o_asq + g * nd + j] = a * a
                    vel[i, k, g] = v
            # The command at the new time (evaluated before the state moves).
            t = (steps[b] + 1) * dt
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 0:  # paper: v = (-s [cos wt, sin wt]) @ basis
                ms = -consts[0]
                w = consts[1]
                wt = w * t
                c = math.cos(wt)
                sn = math.sin(wt)
                x0 = ms * c
                x1 = ms * sn
                msw = ms * w
                y0 = msw * -sn
                y1 = msw * c
                buf[ov] = x0 * 1.0 + x1 * 0.0
                buf[odv] = y0 * 1.0 + y1 * 0.0
                if d == 2:
                    buf[ov + 1] = x0 * 0.0 + x1 * 1.0
                    buf[odv + 1] = y0 * 0.0 + y1 * 1.0
                elif d == 3:
                    buf[ov + 1] = x0 * 0.0 + x1 * sqrt_half
                    buf[ov + 2] = x0 * 0.0 + x1 * sqrt_half
                    buf[odv + 1] = y0 * 0.0 + y1 * sqrt_half
                    buf[odv + 2] = y0 * 0.0 + y1 * sqrt_half
            elif kind == 1:  # constant
                for k in range(d):
                    buf[ov + k] = command_params[b, k]
                    buf[odv + k] = 0.0
            elif kind == 2:  # circle
                s = command_params[b, 0]
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = s * (c * u + sn * w)
                    buf[odv + k] = som * (c * w - sn * u)
            elif kind == 3:  # lissajous
                a = command_params[b, 0] / sqrt2
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = a * (c1 * u + c2 * w)
                    buf[odv + k] = aom * (-s1 * u - 2.0 * s2 * w)
            else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc); summed below
                dk = d * nc
                oc = o_cmd + g * 2 * dk
                for k in range(d):
                    for j in range(nc):
                        idx = k * nc + j
                        amp = command_params[b, idx]
                        om = command_params[b, dk + idx]
                        th = om * t + command_params[b, 2 * dk + idx]
                        buf[oc + 2 * k * nc + j] = amp * math.sin(th)
                        buf[oc + (2 * k + 1) * nc + j] = amp * om * math.cos(th)
            # The state, in relative coordinates.
            for k in range(d):
                pv[0, k, g] = object_pos[b, k]
                pv[1, k, g] = object_vel[b, k]
            for i in range(n):
                for k in range(d):
                    qq[0, i, k, g] = robot_pos[b, i, k] - object_pos[b, k]

        # dynamics.step_zoh: RK4 (Runge-Kutta-Nystrom) in relative coordinates; qq[0] is q,
        # qq[1] the midpoint, qq[2] the end point, qq[3] the corrected end point.
        for _ in range(n_sub):
            for i in range(n):
                for k in range(d):
                    for g in range(ng):
                        w = vel[i, k, g] - pv[1, k, g]
                        qq[1, i, k, g] = w * half + qq[0, i, k, g]
                        qq[2, i, k, g] = w * h + qq[0, i, k, g]
            # The four stages' accelerations a1..a4 (dynamics._acceleration_t): Nystrom, of
            # q, the midpoint, the corrected midpoint and the corrected end point.
            for stage in range(4):
                src = 0
                if stage == 1:
                    src = 1
                elif stage == 2:
                    src = 1
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[1, i, k, g] = qq[1, i, k, g] - acc[0, k, g] * c3
                elif stage == 3:
                    src = 3
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[3, i, k, g] = qq[2, i, k, g] - acc[1, k, g] * c4
                for i in range(n):
                    for g in range(ng):
                        coef[i, g] = 0.0
                    for k in range(d):
                        for g in range(ng):
                            x = qq[src, i, k, g]
                            coef[i, g] = x * x + coef[i, g]
                    for g in range(ng):
                        c = math.sqrt(coef[i, g])
                        c += _TINY
                        c = radius / c
                        c -= 1.0
                        if c < 0.0:  # np.maximum(c, 0.0): NaN stays NaN
                            c = 0.0
                        coef[i, g] = c * neg_gain
                for k in range(d):
                    if lanes:  # B = 1: two lanes (even, odd robots), blocks of 8 unrolled
                        l0 = 0.0
                        l1 = 0.0
                        i = 0
                        while n - i >= 8:
                            for r in (6, 4, 2, 0):
                                l0 = qq[src, i + r, k, 0] * coef[i + r, 0] + l0
                                l1 = qq[src, i + r + 1, k, 0] * coef[i + r + 1, 0] + l1
                            i += 8
                        while i < n:
                            l0 = qq[src, i, k, 0] * coef[i, 0] + l0
                            if i + 1 < n:
                                l1 = qq[src, i + 1, k, 0] * coef[i + 1, 0] + l1
                            else:
                                l1 = 0.0 + l1
                            i += 2
                        acc[stage, k, 0] = 0.0 + (l0 + l1)
                    else:  # left to right
                        for g in range(ng):
                            acc[stage, k, g] = 0.0
                        for i in range(n):
                            for g in range(ng):
                                acc[stage, k, g] = qq[src, i, k, g] * coef[i, g] + acc[stage, k, g]
            for k in range(d):
                for g in range(ng):
                    a1 = acc[0, k, g]
                    a2 = acc[1, k, g]
                    a3 = acc[2, k, g]
                    a4 = acc[3, k, g]
                    dp = (a1 + a2 + a3) * cp
                    pv[2, k, g] = dp
                    vk = pv[1, k, g]
                    pv[0, k, g] = pv[0, k, g] + vk * h + dp
                    pv[1, k, g] = vk + (a1 + a4 + (a2 + a3) * 2.0) * cv
            for i in range(n):
                for k in range(d):
                    for g in range(ng):
                        qq[0, i, k, g] = qq[2, i, k, g] - pv[2, k, g]

        for g in range(ng):
            b = b0 + g
            st = steps[b] + 1
            for k in range(d):
                object_pos[b, k] = pv[0, k, g]
                object_vel[b, k] = pv[1, k, g]
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = robot_pos[b, i, k] + vel[i, k, g] * dt
            steps[b] = st
            time[b] = st * dt

            # TransportSim.step after the physics. The workspace rule watches the robots of
            # StepContext.team_dist2: in a scenario, the failed one (held still by this
            # step's failure stage) counts 0 there (sim._team_dist2).
            dmin = 0.0
            dmax = 0.0
            for i in range(n):
                x0 = robot_pos[b, i, 0] - object_pos[b, 0]
                obs[b, i * d] = robot_pos[b, i, 0] - object_pos[b, 0]  # robot_rel_pos
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                    obs[b, i * d + 1] = robot_pos[b, i, 1] - object_pos[b, 1]  # robot_rel_pos
                    t1 = x1 * x1
                    if d > 2:
                        x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                        obs[b, i * d + 2] = robot_pos[b, i, 2] - object_pos[b, 2]  # robot_rel_pos
                        t2 = x2 * x2
                d2 = _dot_short(x0 * x0, t1, t2, d)
                watched = d2
                if i == 0:
                    dmin = d2
                    dmax = watched
                else:  # np.minimum / np.maximum chains: NaN propagates
                    if d2 < dmin or d2 != d2:
                        dmin = d2
                    if watched > dmax or watched != watched:
                        dmax = watched
                pi = radius - math.sqrt(d2)
                if pi < 0.0:
                    pi = 0.0
                pen[b, i] = pi
                buf[o_pen + i] = pi

            # The sums (numpy's pairwise summation), on the stack in the scratch buffer.
            for jb in range(n_jobs):
                ej = o_jobs + 3 * jb
                buf[o_stack] = buf[ej] + g * buf[ej + 2]
                buf[o_stack + 1] = buf[ej + 1]
                buf[o_stack + 2] = 0.0
                top = 1
                nv = 0
                while top > 0:
                    top -= 1
                    ep = 3 * top
                    s0 = int(buf[o_stack + ep])
                    m = int(buf[o_stack + ep + 1])
                    if buf[o_stack + ep + 2] == 1.0:
                        nv -= 1
                        buf[o_vals + nv - 1] = buf[o_vals + nv - 1] + buf[o_vals + nv]
                    elif m < 8:
                        res = 0.0
                        for i in range(s0, s0 + m):
                            res += buf[i]
                        buf[o_vals + nv] = res
                        nv += 1
                    elif m <= 128:  # eight accumulators, as numpy's pairwise_sum
                        r0 = buf[s0]
                        r1 = buf[s0 + 1]
                        r2 = buf[s0 + 2]
                        r3 = buf[s0 + 3]
                        r4 = buf[s0 + 4]
                        r5 = buf[s0 + 5]
                        r6 = buf[s0 + 6]
                        r7 = buf[s0 + 7]
                        i = s0 + 8
                        stop = s0 + m - m % 8
                        while i < stop:
                            r0 += buf[i]
                            r1 += buf[i + 1]
                            r2 += buf[i + 2]
                            r3 += buf[i + 3]
                            r4 += buf[i + 4]
                            r5 += buf[i + 5]
                            r6 += buf[i + 6]
                            r7 += buf[i + 7]
                            i += 8
                        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
                        while i < s0 + m:
                            res += buf[i]
                            i += 1
                        buf[o_vals + nv] = res
                        nv += 1
                    else:  # longer runs: two halves, a multiple of 8 first
                        m2 = m // 2
                        m2 -= m2 % 8
                        buf[o_stack + ep + 2] = 1.0  # after both halves: add them
                        buf[o_stack + ep + 3] = s0 + m2  # right half, summed second
                        buf[o_stack + ep + 4] = m - m2
                        buf[o_stack + ep + 5] = 0.0
                        buf[o_stack + ep + 6] = s0  # left half, summed first
                        buf[o_stack + ep + 7] = m2
                        buf[o_stack + ep + 8] = 0.0
                        top += 3
                buf[o_sums + jb] = buf[o_vals]
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 4:
                for k in range(d):
                    buf[ov + k] = buf[o_sums + j_cmd + 2 * k]
                    buf[odv + k] = buf[o_sums + j_cmd + 2 * k + 1]

            sq_v = 0.0
            sq_e = 0.0
            t1 = 0.0
            t2 = 0.0
            u1 = 0.0
            u2 = 0.0
            for k in range(d):
                vo = pv[1, k, g]
                vc = buf[ov + k]
                e = vo - vc
                command_vel[b, k] = vc
                command_acc[b, k] = buf[odv + k]
                if k == 0:
                    sq_v = vo * vo
                    sq_e = e * e
                elif k == 1:
                    t1 = vo * vo
                    u1 = e * e
                else:
                    t2 = vo * vo
                    u2 = e * e
                obs[b, nd + k] = vo  # object_vel
                obs[b, nd + d + k] = vc  # command_vel
                obs[b, nd + 2 * d + k] = buf[odv + k]  # command_acc
                obs[b, nd + 3 * d + k] = vo - vc  # tracking_error
            speed2 = _dot_short(sq_v, t1, t2, d)
            e_norm = math.sqrt(_dot_short(sq_e, u1, u2, d))

            ls = lost_steps[b] + 1
            if dmin < radius2 or e_norm < tolerance:
                ls = 0
            lost_steps[b] = ls
            # The termination rules, in task.TERMINATION_RULES order (the first that fires
            # gives the code).
            f_separation = not (dmax <= sep2)
            f_object_speed = not (speed2 <= speed2_max)
            f_lost_contact = lost_limit >= 0 and ls >= lost_limit
            ended = f_separation or f_object_speed or f_lost_contact
            rc = 0
            if f_separation:
                rc = 1
            elif f_object_speed:
                rc = 2
            elif f_lost_contact:
                rc = 3
            code[b] = rc
            terminated[b] = ended
            truncated[b] = st >= episode_steps and not ended

            # The reward terms, in task.REWARD_TERMS order, and their sum in that order.
            # reward_tracking
            r_tracking = -e_norm
            # reward_action
            r_action = 0.0
            if j_action >= 0:  # (a * a).mean(axis=1)
                r_action = -w_action * (buf[o_sums + j_action] / nd)
            # reward_penetration
            r_penetration = 0.0
            if j_pen >= 0:
                r_penetration = -w_pen * buf[o_sums + j_pen]
            # reward_termination
            r_termination = 0.0
            if ended:
                r_termination = term_scale * (episode_steps - st)
            terms[b, 0] = r_tracking
            terms[b, 1] = r_action
            terms[b, 2] = r_penetration
            terms[b, 3] = r_termination
            reward[b] = r_tracking + r_action + r_penetration + r_termination
            err[b] = e_norm
    return -1


def _scenario_step(
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    action,
    params,
    kind,
    consts,
    obs,
    reward,
    terms,
    err,
    pen,
    code,
    terminated,
    truncated,
    contact_gain,
    speed_scale,
    action_delay,
    action_history,
    failure,
    force_amplitude,
    force_phase,
    noise_key,
    last_actions,
    robot_vel,
    scenario,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    nh = action_history.shape[1]
    if action_history.shape != (nb, nh, n, d):
        raise ValueError("scenario_step: inconsistent array shapes")
    history = action_history.reshape((nb, nh * n * d))  # the delay line, robot by robot
    _check_scenario(scenario)
    # The observation options (task.active_fields): the blocks of each, written after the
    # fixed fields; their memory (the last actions, the robots' velocities) kept here.
    c_last_action = int(scenario[S_OBSERVE_LAST_ACTIONS])
    c_robot_vel = int(scenario[S_OBSERVE_ROBOT_VELOCITY])
    n_opt = c_last_action * nd + c_robot_vel * nd
    if last_actions.shape != (nb, c_last_action, n, d) or robot_vel.shape != (nb, n, d):
        raise ValueError("scenario_step: inconsistent array shapes")
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or action.shape != (nb, nd)
        or obs.shape != (nb, nd + 4 * d + n_opt)
        or reward.shape[0] != nb
        or terms.shape != (nb, 4)
        or err.shape[0] != nb
        or pen.shape != (nb, n)
        or code.shape[0] != nb
        or terminated.shape[0] != nb
        or truncated.shape[0] != nb
    ):
        raise ValueError("scenario_step: inconsistent array shapes")
    if params.shape[0] < N_PARAMS:
        raise ValueError("scenario_step: params must have the entries of step_params")
    _check_kind(kind, consts, d, command_params.shape[1])
    # The scenario (scenario_spec): which stages, parameters and sensors are on.
    speed_limits = scenario[S_HAS_SPEED_LIMITS] != 0.0
    n_delay = int(scenario[S_DELAY_LINE])
    fails = scenario[S_HAS_FAILURE] != 0.0
    gain_varies = scenario[S_HAS_CONTACT_GAIN] != 0.0
    drag = scenario[S_OBJECT_DRAG]
    forced = scenario[S_HAS_FORCE] != 0.0
    sigma_robot_pos = scenario[S_POSITION_NOISE]
    sigma_object_vel = scenario[S_VELOCITY_NOISE]
    sigma_robot_vel = scenario[S_VELOCITY_NOISE] if scenario[S_OBSERVE_ROBOT_VELOCITY] != 0.0 else 0.0
    omega = scenario[S_OMEGA]
    classic = drag != 0.0 or forced  # dynamics._step_rk4 instead of the Nystrom form
    if (
        (gain_varies and contact_gain.shape[0] != nb)
        or (speed_limits and speed_scale.shape != (nb, n))
        or (n_delay > 0 and (action_delay.shape[0] != nb or history.shape != (nb, n_delay * nd)))
        or (fails and failure.shape != (nb, 2))
        or (forced and (force_amplitude.shape != (nb, d) or force_phase.shape != (nb, d)))
        or ((sigma_robot_pos > 0.0 or sigma_object_vel > 0.0 or sigma_robot_vel > 0.0) and noise_key.shape[0] != nb)
    ):
        raise ValueError("scenario_step: inconsistent array shapes")

    # Nothing moves if an action is not finite (or a hidden parameter is out of range).
    for b in range(nb):
        for j in range(nd):
            if not math.isfinite(action[b, j]):
                return b
    staged = speed_limits or n_delay > 0 or fails  # an action stage is on
    if staged:
        for b in range(nb):
            if n_delay > 0 and not 0 <= action_delay[b] <= n_delay:
                raise ValueError("scenario_step: an action_delay is outside [0, the delay line]")
            if fails and failure[b, 0] >= n:
                raise ValueError("scenario_step: a failing robot is not one of the robots")

    dt = params[P_CONTROL_DT]
    n_sub = int(params[P_N_SUBSTEPS])
    radius = params[P_CONTACT_RADIUS]
    neg_gain = -params[P_CONTACT_GAIN]
    vmax = params[P_MAX_ROBOT_SPEED]
    w_action = params[P_ACTION_PENALTY]
    w_pen = params[P_PENETRATION_PENALTY]
    term_scale = params[P_TERM_SCALE]
    radius2 = params[P_RADIUS2]
    sep2 = params[P_SEP2]
    speed2_max = params[P_SPEED2]
    tolerance = params[P_TRACKING_TOLERANCE]
    lost_limit = int(params[P_LOST_CONTACT_STEPS])
    episode_steps = int(params[P_EPISODE_STEPS])
    # dynamics.step_zoh's constants (and _step_rk4's h / 6).
    h = dt / n_sub
    half = 0.5 * h
    c3 = half * half
    c4 = half * h
    cp = h * h / 6.0
    cv = h / 6.0
    lanes = nb == 1  # numpy's sum over robots at B = 1 (see compiled's docstring)
    nc = int(consts[0]) if kind == 4 else 0
    sqrt_half = math.sqrt(0.5)
    sqrt2 = math.sqrt(2.0)

    # Copies are stepped in groups of up to _GROUP: the physics runs with the copies of a
    # group innermost (independent chains of square roots and divisions side by side, which
    # LLVM also vectorises), everything else copy by copy. One scratch buffer: "lanes"
    # blocks have a last axis of _GROUP (one entry per copy of the group), the others are
    # flat at offsets o_*.
    gs = _GROUP
    o_q = 0  # q, q_mid, q_end, q_end - a2 c4: lanes (4, n, d)
    o_vel = o_q + 4 * nd * gs  # robot velocities: lanes (n, d)
    o_coef = o_vel + nd * gs  # lanes (n + 2): n coefficients, -contact gain, start time
    o_a = o_coef + (n + 2) * gs  # a1..a4: lanes (4, d)
    # Lanes (12, d): p, v, dp; _step_rk4's stage velocities v, v2, v3, v4; the external
    # force's amplitude and phase, and the force at a substep's three stage times.
    o_p = o_a + 4 * d * gs
    o_vc = o_p + 12 * d * gs  # per copy of the group: v_c (d), dv_c (d)
    o_dvc = o_vc + d * gs
    o_asq = o_dvc + d * gs  # per copy: action squares (nd)
    o_cmd = o_asq + nd * gs  # per copy: random_smooth terms, v_c,k at 2k nc, dv_c,k at (2k+1) nc
    o_pen = o_cmd + 2 * d * nc * gs  # the copy's penetrations (n)
    o_z = o_pen + n  # the copy's sensor noise
    o_sensed = o_z + nd + 1  # the copy's sensed state (each sensor's array)
    o_jobs = o_sensed + 2 * nd + d  # (start, length, stride per copy of the group) of each sum
    o_sums = o_jobs + 3 * (2 + 2 * d)
    o_stack = o_sums + 2 + 2 * d
    o_vals = o_stack + 3 * _STACK_ENTRIES
    buf = np.empty(o_vals + _STACK_VALUES)
    # Views of the lanes blocks, indexed by loop variables only (which lets LLVM drop the
    # negative-index checks and keep the copies' loops tight).
    qq = buf[o_q : o_q + 4 * nd * gs].reshape((4, n, d, gs))
    vel = buf[o_vel : o_vel + nd * gs].reshape((n, d, gs))
    coef = buf[o_coef : o_coef + (n + 2) * gs].reshape((n + 2, gs))
    acc = buf[o_a : o_a + 4 * d * gs].reshape((4, d, gs))
    pv = buf[o_p : o_p + 12 * d * gs].reshape((12, d, gs))
    # The sums each copy needs: the action mean, the penetration sum, random_smooth's.
    n_jobs = 0
    j_action = -1
    j_pen = -1
    if w_action != 0.0:
        j_action = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_asq
        buf[o_jobs + 3 * n_jobs + 1] = nd
        buf[o_jobs + 3 * n_jobs + 2] = nd
        n_jobs += 1
    if w_pen != 0.0:
        j_pen = n_jobs
        buf[o_jobs + 3 * n_jobs] = o_pen
        buf[o_jobs + 3 * n_jobs + 1] = n
        buf[o_jobs + 3 * n_jobs + 2] = 0
        n_jobs += 1
    j_cmd = n_jobs
    if kind == 4:
        for k in range(2 * d):
            buf[o_jobs + 3 * n_jobs] = o_cmd + k * nc
            buf[o_jobs + 3 * n_jobs + 1] = nc
            buf[o_jobs + 3 * n_jobs + 2] = 2 * d * nc
            n_jobs += 1

    for b0 in range(0, nb, gs):
        ng = min(gs, nb - b0)
        for g in range(ng):
            b = b0 + g
            # The robot whose velocity is zero (the failure stage), -1 for none.
            failed = -1
            if fails and failure[b, 0] >= 0 and steps[b] >= failure[b, 1]:
                failed = failure[b, 0]
            # Action: clipped, scaled, squared (for (a * a).mean(axis=1)), then the
            # scenario's stages in task.ACTION_STAGES order.
            for i in range(n):
                for k in range(d):
                    j = i * d + k
                    a = action[b, j]
                    if a > 1.0:
                        a = 1.0
                    elif a < -1.0:
                        a = -1.0
                    v = a * vmax
                    buf[o_asq + g * nd + j] = a * a
                    for r in range(c_last_action - 1, 0, -1):  # newest first
                        last_actions[b, r, i, k] = last_actions[b, r - 1, i, k]
                    if c_last_action > 0:
                        last_actions[b, 0, i, k] = a
                    if staged:
                        if speed_limits:
                            v = v * speed_scale[b, i]
                        if n_delay > 0:  # history[b, r * nd + j]: the command r + 1 steps ago
                            now = v
                            lag = action_delay[b]
                            if lag > 0:
                                v = history[b, (lag - 1) * nd + j]
                            for r in range(n_delay - 1, 0, -1):
                                history[b, r * nd + j] = history[b, (r - 1) * nd + j]
                            history[b, j] = now
                        if i == failed:
                            v = 0.0
                    if c_robot_vel > 0:  # what the robot holds
                        robot_vel[b, i, k] = v
                    vel[i, k, g] = v
            coef[n, g] = neg_gain
            if gain_varies:
                coef[n, g] = -contact_gain[b]
            if forced:
                coef[n + 1, g] = time[b]
                for k in range(d):
                    pv[7, k, g] = force_amplitude[b, k]
                    pv[8, k, g] = force_phase[b, k]
            # The command at the new time (evaluated before the state moves).
            t = (steps[b] + 1) * dt
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 0:  # paper: v = (-s [cos wt, sin wt]) @ basis
                ms = -consts[0]
                w = consts[1]
                wt = w * t
                c = math.cos(wt)
                sn = math.sin(wt)
                x0 = ms * c
                x1 = ms * sn
                msw = ms * w
                y0 = msw * -sn
                y1 = msw * c
                buf[ov] = x0 * 1.0 + x1 * 0.0
                buf[odv] = y0 * 1.0 + y1 * 0.0
                if d == 2:
                    buf[ov + 1] = x0 * 0.0 + x1 * 1.0
                    buf[odv + 1] = y0 * 0.0 + y1 * 1.0
                elif d == 3:
                    buf[ov + 1] = x0 * 0.0 + x1 * sqrt_half
                    buf[ov + 2] = x0 * 0.0 + x1 * sqrt_half
                    buf[odv + 1] = y0 * 0.0 + y1 * sqrt_half
                    buf[odv + 2] = y0 * 0.0 + y1 * sqrt_half
            elif kind == 1:  # constant
                for k in range(d):
                    buf[ov + k] = command_params[b, k]
                    buf[odv + k] = 0.0
            elif kind == 2:  # circle
                s = command_params[b, 0]
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = s * (c * u + sn * w)
                    buf[odv + k] = som * (c * w - sn * u)
            elif kind == 3:  # lissajous
                a = command_params[b, 0] / sqrt2
                om = command_params[b, 1]
                th = om * t + command_params[b, 2]
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    u = command_params[b, 3 + k]
                    w = command_params[b, 3 + d + k]
                    buf[ov + k] = a * (c1 * u + c2 * w)
                    buf[odv + k] = aom * (-s1 * u - 2.0 * s2 * w)
            else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc); summed below
                dk = d * nc
                oc = o_cmd + g * 2 * dk
                for k in range(d):
                    for j in range(nc):
                        idx = k * nc + j
                        amp = command_params[b, idx]
                        om = command_params[b, dk + idx]
                        th = om * t + command_params[b, 2 * dk + idx]
                        buf[oc + 2 * k * nc + j] = amp * math.sin(th)
                        buf[oc + (2 * k + 1) * nc + j] = amp * om * math.cos(th)
            # The state, in relative coordinates.
            for k in range(d):
                pv[0, k, g] = object_pos[b, k]
                pv[1, k, g] = object_vel[b, k]
            for i in range(n):
                for k in range(d):
                    qq[0, i, k, g] = robot_pos[b, i, k] - object_pos[b, k]

        # dynamics.step_zoh: RK4 (Runge-Kutta-Nystrom) in relative coordinates; qq[0] is q,
        # qq[1] the midpoint, qq[2] the end point, qq[3] the corrected end point.
        # With drag or an external force, dynamics._step_rk4: classical RK4 on (q, v), qq[1]
        # the stage's point q + c (v_i - v_s) and pv[3:7] the stage velocities v, v2, v3, v4.
        tau_end = -1.0  # the last substep's end time tau + h
        for sub in range(n_sub):
            tau = sub * h
            if classic:
                for k in range(d):
                    for g in range(ng):
                        pv[3, k, g] = pv[1, k, g]
            if forced:  # F = A sin(omega (t0 + tau_s) + phi) at tau, tau + h/2, tau + h
                for j in range(3):
                    tau_s = tau
                    if j == 1:
                        tau_s = tau + half
                    elif j == 2:
                        tau_s = tau + h
                    for k in range(d):
                        for g in range(ng):
                            if j == 0 and tau == tau_end:  # the same time: the same value
                                pv[9, k, g] = pv[11, k, g]
                            else:
                                ph = omega * (coef[n + 1, g] + tau_s) + pv[8, k, g]
                                pv[9 + j, k, g] = pv[7, k, g] * math.sin(ph)
                tau_end = tau + h
            if not classic:
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            w = vel[i, k, g] - pv[1, k, g]
                            qq[1, i, k, g] = w * half + qq[0, i, k, g]
                            qq[2, i, k, g] = w * h + qq[0, i, k, g]
            # The four stages' accelerations a1..a4 (dynamics._acceleration_t): Nystrom, of
            # q, the midpoint, the corrected midpoint and the corrected end point.
            for stage in range(4):
                src = 0
                if classic:
                    if stage > 0:
                        src = 1
                        step_c = half if stage < 3 else h
                        for i in range(n):
                            for k in range(d):
                                for g in range(ng):
                                    w = vel[i, k, g] - pv[2 + stage, k, g]
                                    qq[1, i, k, g] = qq[0, i, k, g] + step_c * w
                elif stage == 1:
                    src = 1
                elif stage == 2:
                    src = 1
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[1, i, k, g] = qq[1, i, k, g] - acc[0, k, g] * c3
                elif stage == 3:
                    src = 3
                    for i in range(n):
                        for k in range(d):
                            for g in range(ng):
                                qq[3, i, k, g] = qq[2, i, k, g] - acc[1, k, g] * c4
                for i in range(n):
                    for g in range(ng):
                        coef[i, g] = 0.0
                    for k in range(d):
                        for g in range(ng):
                            x = qq[src, i, k, g]
                            coef[i, g] = x * x + coef[i, g]
                    for g in range(ng):
                        c = math.sqrt(coef[i, g])
                        c += _TINY
                        c = radius / c
                        c -= 1.0
                        if c < 0.0:  # np.maximum(c, 0.0): NaN stays NaN
                            c = 0.0
                        coef[i, g] = c * coef[n, g]
                for k in range(d):
                    if lanes:  # B = 1: two lanes (even, odd robots), blocks of 8 unrolled
                        l0 = 0.0
                        l1 = 0.0
                        i = 0
                        while n - i >= 8:
                            for r in (6, 4, 2, 0):
                                l0 = qq[src, i + r, k, 0] * coef[i + r, 0] + l0
                                l1 = qq[src, i + r + 1, k, 0] * coef[i + r + 1, 0] + l1
                            i += 8
                        while i < n:
                            l0 = qq[src, i, k, 0] * coef[i, 0] + l0
                            if i + 1 < n:
                                l1 = qq[src, i + 1, k, 0] * coef[i + 1, 0] + l1
                            else:
                                l1 = 0.0 + l1
                            i += 2
                        acc[stage, k, 0] = 0.0 + (l0 + l1)
                    else:  # left to right
                        for g in range(ng):
                            acc[stage, k, g] = 0.0
                        for i in range(n):
                            for g in range(ng):
                                acc[stage, k, g] = qq[src, i, k, g] * coef[i, g] + acc[stage, k, g]
                if classic:  # _step_rk4's accel: - drag v_s + F(t0 + tau_s); the next v_s
                    row = 9  # F at tau_s: tau, tau + h/2 (stages 1, 2) or tau + h
                    if stage == 1 or stage == 2:
                        row = 10
                    elif stage == 3:
                        row = 11
                    for k in range(d):
                        for g in range(ng):
                            a = acc[stage, k, g]
                            if drag != 0.0:
                                a -= drag * pv[3 + stage, k, g]
                            if forced:
                                a += pv[row, k, g]
                            acc[stage, k, g] = a
                    if stage < 3:
                        step_c = half if stage < 2 else h
                        for k in range(d):
                            for g in range(ng):
                                pv[4 + stage, k, g] = pv[3, k, g] + step_c * acc[stage, k, g]
            if classic:
                for k in range(d):
                    for g in range(ng):
                        v1 = pv[3, k, g]
                        dp = cv * (((v1 + 2.0 * pv[4, k, g]) + 2.0 * pv[5, k, g]) + pv[6, k, g])
                        a1 = acc[0, k, g]
                        da = ((a1 + 2.0 * acc[1, k, g]) + 2.0 * acc[2, k, g]) + acc[3, k, g]
                        pv[1, k, g] = v1 + cv * da
                        pv[0, k, g] = pv[0, k, g] + dp
                        pv[2, k, g] = dp
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            x = qq[0, i, k, g] + h * vel[i, k, g]
                            qq[0, i, k, g] = x - pv[2, k, g]
            else:
                for k in range(d):
                    for g in range(ng):
                        a1 = acc[0, k, g]
                        a2 = acc[1, k, g]
                        a3 = acc[2, k, g]
                        a4 = acc[3, k, g]
                        dp = (a1 + a2 + a3) * cp
                        pv[2, k, g] = dp
                        vk = pv[1, k, g]
                        pv[0, k, g] = pv[0, k, g] + vk * h + dp
                        pv[1, k, g] = vk + (a1 + a4 + (a2 + a3) * 2.0) * cv
                for i in range(n):
                    for k in range(d):
                        for g in range(ng):
                            qq[0, i, k, g] = qq[2, i, k, g] - pv[2, k, g]

        for g in range(ng):
            b = b0 + g
            st = steps[b] + 1
            for k in range(d):
                object_pos[b, k] = pv[0, k, g]
                object_vel[b, k] = pv[1, k, g]
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = robot_pos[b, i, k] + vel[i, k, g] * dt
            steps[b] = st
            time[b] = st * dt

            # TransportSim.step after the physics. The workspace rule watches the robots of
            # StepContext.team_dist2: in a scenario, the failed one (held still by this
            # step's failure stage) counts 0 there (sim._team_dist2).
            dmin = 0.0
            dmax = 0.0
            left = -1
            if fails and failure[b, 0] >= 0 and st - 1 >= failure[b, 1]:
                left = failure[b, 0]
            for i in range(n):
                x0 = robot_pos[b, i, 0] - object_pos[b, 0]
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                    t1 = x1 * x1
                    if d > 2:
                        x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                        t2 = x2 * x2
                d2 = _dot_short(x0 * x0, t1, t2, d)
                watched = 0.0 if i == left else d2
                if i == 0:
                    dmin = d2
                    dmax = watched
                else:  # np.minimum / np.maximum chains: NaN propagates
                    if d2 < dmin or d2 != d2:
                        dmin = d2
                    if watched > dmax or watched != watched:
                        dmax = watched
                pi = radius - math.sqrt(d2)
                if pi < 0.0:
                    pi = 0.0
                pen[b, i] = pi
                buf[o_pen + i] = pi

            # The sums (numpy's pairwise summation), on the stack in the scratch buffer.
            for jb in range(n_jobs):
                ej = o_jobs + 3 * jb
                buf[o_stack] = buf[ej] + g * buf[ej + 2]
                buf[o_stack + 1] = buf[ej + 1]
                buf[o_stack + 2] = 0.0
                top = 1
                nv = 0
                while top > 0:
                    top -= 1
                    ep = 3 * top
                    s0 = int(buf[o_stack + ep])
                    m = int(buf[o_stack + ep + 1])
                    if buf[o_stack + ep + 2] == 1.0:
                        nv -= 1
                        buf[o_vals + nv - 1] = buf[o_vals + nv - 1] + buf[o_vals + nv]
                    elif m < 8:
                        res = 0.0
                        for i in range(s0, s0 + m):
                            res += buf[i]
                        buf[o_vals + nv] = res
                        nv += 1
                    elif m <= 128:  # eight accumulators, as numpy's pairwise_sum
                        r0 = buf[s0]
                        r1 = buf[s0 + 1]
                        r2 = buf[s0 + 2]
                        r3 = buf[s0 + 3]
                        r4 = buf[s0 + 4]
                        r5 = buf[s0 + 5]
                        r6 = buf[s0 + 6]
                        r7 = buf[s0 + 7]
                        i = s0 + 8
                        stop = s0 + m - m % 8
                        while i < stop:
                            r0 += buf[i]
                            r1 += buf[i + 1]
                            r2 += buf[i + 2]
                            r3 += buf[i + 3]
                            r4 += buf[i + 4]
                            r5 += buf[i + 5]
                            r6 += buf[i + 6]
                            r7 += buf[i + 7]
                            i += 8
                        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
                        while i < s0 + m:
                            res += buf[i]
                            i += 1
                        buf[o_vals + nv] = res
                        nv += 1
                    else:  # longer runs: two halves, a multiple of 8 first
                        m2 = m // 2
                        m2 -= m2 % 8
                        buf[o_stack + ep + 2] = 1.0  # after both halves: add them
                        buf[o_stack + ep + 3] = s0 + m2  # right half, summed second
                        buf[o_stack + ep + 4] = m - m2
                        buf[o_stack + ep + 5] = 0.0
                        buf[o_stack + ep + 6] = s0  # left half, summed first
                        buf[o_stack + ep + 7] = m2
                        buf[o_stack + ep + 8] = 0.0
                        top += 3
                buf[o_sums + jb] = buf[o_vals]
            ov = o_vc + g * d
            odv = o_dvc + g * d
            if kind == 4:
                for k in range(d):
                    buf[ov + k] = buf[o_sums + j_cmd + 2 * k]
                    buf[odv + k] = buf[o_sums + j_cmd + 2 * k + 1]

            sq_v = 0.0
            sq_e = 0.0
            t1 = 0.0
            t2 = 0.0
            u1 = 0.0
            u2 = 0.0
            for k in range(d):
                vo = pv[1, k, g]
                vc = buf[ov + k]
                e = vo - vc
                command_vel[b, k] = vc
                command_acc[b, k] = buf[odv + k]
                if k == 0:
                    sq_v = vo * vo
                    sq_e = e * e
                elif k == 1:
                    t1 = vo * vo
                    u1 = e * e
                else:
                    t2 = vo * vo
                    u2 = e * e
            # The sensed state (sim._Sensed): each sensor's array plus its sigma times
            # task.sensor_normals of the copy's key, the step and the sensor's stream.
            if sigma_robot_pos > 0.0:  # stream 0: robot_pos + position_noise * z
                base = _noise_base(noise_key[b], st, 0)
                pairs = (nd + 1) // 2
                for p in range(pairs):
                    zc, zs = _normal_pair(base, p, pairs)
                    buf[o_z + p] = zc
                    buf[o_z + pairs + p] = zs
                for i in range(n):
                    for k in range(d):
                        buf[o_sensed + i * d + k] = robot_pos[b, i, k] + sigma_robot_pos * buf[o_z + i * d + k]
            else:
                for i in range(n):
                    for k in range(d):
                        buf[o_sensed + i * d + k] = robot_pos[b, i, k]
            if sigma_object_vel > 0.0:  # stream 1: object_vel + velocity_noise * z
                base = _noise_base(noise_key[b], st, 1)
                pairs = (d + 1) // 2
                for p in range(pairs):
                    zc, zs = _normal_pair(base, p, pairs)
                    buf[o_z + p] = zc
                    buf[o_z + pairs + p] = zs
                for k in range(d):
                    buf[o_sensed + nd + k] = object_vel[b, k] + sigma_object_vel * buf[o_z + k]
            else:
                for k in range(d):
                    buf[o_sensed + nd + k] = object_vel[b, k]
            if sigma_robot_vel > 0.0:  # stream 2: robot_vel + velocity_noise * z
                base = _noise_base(noise_key[b], st, 2)
                pairs = (nd + 1) // 2
                for p in range(pairs):
                    zc, zs = _normal_pair(base, p, pairs)
                    buf[o_z + p] = zc
                    buf[o_z + pairs + p] = zs
                for i in range(n):
                    for k in range(d):
                        buf[o_sensed + nd + d + i * d + k] = robot_vel[b, i, k] + sigma_robot_vel * buf[o_z + i * d + k]
            else:
                for i in range(n):
                    for k in range(d):
                        buf[o_sensed + nd + d + i * d + k] = robot_vel[b, i, k]
            # The observation row, task.OBSERVATION's fields in layout order.
            for i in range(n):
                for k in range(d):
                    obs[b, i * d + k] = buf[o_sensed + i * d + k] - object_pos[b, k]
            for k in range(d):
                obs[b, nd + k] = buf[o_sensed + nd + k]  # object_vel
                obs[b, nd + d + k] = command_vel[b, k]  # command_vel
                obs[b, nd + 2 * d + k] = command_acc[b, k]  # command_acc
                obs[b, nd + 3 * d + k] = buf[o_sensed + nd + k] - command_vel[b, k]  # tracking_error
            # The observation options' fields (task.active_fields), after the fixed ones.
            ot = nd + 4 * d
            for r in range(c_last_action):  # last_action
                for i in range(n):
                    for k in range(d):
                        obs[b, ot + i * d + k] = last_actions[b, r, i, k]
                ot += nd
            if c_robot_vel > 0:  # robot_vel
                for i in range(n):
                    for k in range(d):
                        obs[b, ot + i * d + k] = buf[o_sensed + nd + d + i * d + k]
                ot += nd
            speed2 = _dot_short(sq_v, t1, t2, d)
            e_norm = math.sqrt(_dot_short(sq_e, u1, u2, d))

            ls = lost_steps[b] + 1
            if dmin < radius2 or e_norm < tolerance:
                ls = 0
            lost_steps[b] = ls
            # The termination rules, in task.TERMINATION_RULES order (the first that fires
            # gives the code).
            f_separation = not (dmax <= sep2)
            f_object_speed = not (speed2 <= speed2_max)
            f_lost_contact = lost_limit >= 0 and ls >= lost_limit
            ended = f_separation or f_object_speed or f_lost_contact
            rc = 0
            if f_separation:
                rc = 1
            elif f_object_speed:
                rc = 2
            elif f_lost_contact:
                rc = 3
            code[b] = rc
            terminated[b] = ended
            truncated[b] = st >= episode_steps and not ended

            # The reward terms, in task.REWARD_TERMS order, and their sum in that order.
            # reward_tracking
            r_tracking = -e_norm
            # reward_action
            r_action = 0.0
            if j_action >= 0:  # (a * a).mean(axis=1)
                r_action = -w_action * (buf[o_sums + j_action] / nd)
            # reward_penetration
            r_penetration = 0.0
            if j_pen >= 0:
                r_penetration = -w_pen * buf[o_sums + j_pen]
            # reward_termination
            r_termination = 0.0
            if ended:
                r_termination = term_scale * (episode_steps - st)
            terms[b, 0] = r_tracking
            terms[b, 1] = r_action
            terms[b, 2] = r_penetration
            terms[b, 3] = r_termination
            reward[b] = r_tracking + r_action + r_penetration + r_termination
            err[b] = e_norm
    return -1


# ---------------------------------------------------------------------------- reset
# TransportSim.reset_many after the draws: command.from_uniforms, command.evaluate at t = 0,
# the start (task.STARTS) and the observation, tracking error and penetration of the reset
# rows (sim.observation(), task's tracking error at reset, sim.penetration()).


def _start_uniforms(start_kind, n, d):
    """task.STARTS[...].n_uniforms: random, _even((N + 1) d) + N + 1; paper, 0."""
    if start_kind == 0:
        k = (n + 1) * d
        return k + k % 2 + n + 1
    return 0


def _command_uniforms(kind, consts, d):
    """command.n_uniforms(d) of the built-in families (consts of command_spec)."""
    if kind == 0:
        return 0
    if kind == 1:
        return 0 if consts[2] != 0.0 else 1 + d + d % 2
    plane = 6 if d == 3 else 0
    if kind == 2:
        return 4 + plane
    if kind == 3:
        return 3 + plane
    return 4 * d * int(consts[0])


def _check_sampling(kind, consts, d):
    need = 2
    if kind == 1:
        need = 3 + d
    elif kind != 0:
        need = 4
    if consts.shape[0] < need:
        raise ValueError("consts is too short for reset_rows (use command_spec)")


def _box_muller(u, j, c0, count, out):
    """commands.normals_from_uniforms of u[j, c0 : c0 + count] (count even) into out[:count]."""
    two_pi = 2.0 * math.pi
    for p in range(0, count, 2):
        r = math.sqrt(-2.0 * math.log1p(-u[j, c0 + p]))
        th = two_pi * u[j, c0 + p + 1]
        out[p] = r * math.cos(th)
        out[p + 1] = r * math.sin(th)


def _pairwise_sum(x, start, length, stack, vals):
    """numpy's pairwise summation (np.add.reduce over a contiguous axis) of
    x[start : start + length], without recursion: a stack of (start, length, op) entries
    (float64), op 1 adding the last two values (the step kernels run the same code on their
    scratch buffer)."""
    stack[0] = start
    stack[1] = length
    stack[2] = 0.0
    top = 1
    nv = 0
    while top > 0:
        top -= 1
        ep = 3 * top
        s0 = int(stack[ep])
        m = int(stack[ep + 1])
        if stack[ep + 2] == 1.0:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif m < 8:
            res = 0.0
            for i in range(s0, s0 + m):
                res += x[i]
            vals[nv] = res
            nv += 1
        elif m <= 128:  # eight accumulators, as numpy's pairwise_sum
            r0 = x[s0]
            r1 = x[s0 + 1]
            r2 = x[s0 + 2]
            r3 = x[s0 + 3]
            r4 = x[s0 + 4]
            r5 = x[s0 + 5]
            r6 = x[s0 + 6]
            r7 = x[s0 + 7]
            i = s0 + 8
            stop = s0 + m - m % 8
            while i < stop:
                r0 += x[i]
                r1 += x[i + 1]
                r2 += x[i + 2]
                r3 += x[i + 3]
                r4 += x[i + 4]
                r5 += x[i + 5]
                r6 += x[i + 6]
                r7 += x[i + 7]
                i += 8
            res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
            while i < s0 + m:
                res += x[i]
                i += 1
            vals[nv] = res
            nv += 1
        else:  # longer runs: two halves, a multiple of 8 first
            m2 = m // 2
            m2 -= m2 % 8
            stack[ep + 2] = 1.0  # after both halves: add them
            stack[ep + 3] = s0 + m2  # right half, summed second
            stack[ep + 4] = m - m2
            stack[ep + 5] = 0.0
            stack[ep + 6] = s0  # left half, summed first
            stack[ep + 7] = m2
            stack[ep + 8] = 0.0
            top += 3
    return vals[0]


def _reset_rows(
    u,
    idx,
    start_kind,
    k_start,
    directions,
    start_consts,
    kind,
    consts,
    robot_pos,
    object_pos,
    object_vel,
    time,
    steps,
    lost_steps,
    command_params,
    command_vel,
    command_acc,
    obs,
    err,
    pen,
    noise_key,
    last_actions,
    robot_vel,
    scenario,
):
    nb, n, d = robot_pos.shape
    nd = n * d
    m = idx.shape[0]
    _check_scenario(scenario)
    c_last_action = int(scenario[S_OBSERVE_LAST_ACTIONS])
    c_robot_vel = int(scenario[S_OBSERVE_ROBOT_VELOCITY])
    if (
        object_pos.shape != (nb, d)
        or object_vel.shape != (nb, d)
        or time.shape[0] != nb
        or steps.shape[0] != nb
        or lost_steps.shape[0] != nb
        or command_params.shape[0] != nb
        or command_vel.shape != (nb, d)
        or command_acc.shape != (nb, d)
        or directions.shape != (n, d)
        or u.shape[0] != m
        or obs.shape != (m, nd + 4 * d + c_last_action * nd + c_robot_vel * nd)
        or last_actions.shape != (nb, c_last_action, n, d) or robot_vel.shape != (nb, n, d)
        or err.shape[0] != m
        or pen.shape != (m, n)
    ):
        raise ValueError("reset_rows: inconsistent array shapes")
    if start_kind != 0 and start_kind != 1:
        raise ValueError("start_kind must be 0 (random) or 1 (paper), see start_spec")
    if start_consts.shape[0] < 3 or (start_kind == 1 and start_consts.shape[0] < 3 + nd + d):
        raise ValueError("start_consts is too short (use start_spec)")
    _check_kind(kind, consts, d, command_params.shape[1])
    _check_sampling(kind, consts, d)
    if k_start != _start_uniforms(start_kind, n, d):
        raise ValueError("k_start is not the start's number of uniforms (see reset_uniforms)")
    k_params = int(scenario[S_PARAMETER_UNIFORMS])
    if u.shape[1] != k_start + _command_uniforms(kind, consts, d) + k_params:
        raise ValueError("u has the wrong number of columns (see reset_uniforms)")
    sigma_robot_pos = scenario[S_POSITION_NOISE]
    sigma_object_vel = scenario[S_VELOCITY_NOISE]
    sigma_robot_vel = scenario[S_VELOCITY_NOISE] if scenario[S_OBSERVE_ROBOT_VELOCITY] != 0.0 else 0.0
    if (sigma_robot_pos > 0.0 or sigma_object_vel > 0.0 or sigma_robot_vel > 0.0) and noise_key.shape[0] != nb:
        raise ValueError("reset_rows: inconsistent array shapes")
    rows = np.empty(m, dtype=np.int64)
    for j in range(m):  # numpy's indexing: negative indices count from the end
        b = idx[j]
        if b < 0:
            b += nb
        if b < 0 or b >= nb:
            raise IndexError("reset_rows: index out of range")
        rows[j] = b

    radius = start_consts[0]
    pos_noise = start_consts[1]
    vel_noise = start_consts[2]
    two_pi = 2.0 * math.pi
    k_ball = (n + 1) * d
    k_dir = k_ball + k_ball % 2
    nc = int(consts[0]) if kind == 4 else 0
    g = np.empty(max(k_dir, 8))  # normals
    tmp = np.empty(max(3 * d * nc, 9))  # the command's parameter rows before writing
    terms = np.empty(max(2 * nc, 1))
    stack = np.empty(3 * _STACK_ENTRIES)
    vals = np.empty(_STACK_VALUES)
    z = np.empty(nd + 1)
    sensed = np.empty(2 * nd + d)

    for j in range(m):
        b = rows[j]
        uc = k_start
        # command.from_uniforms, then command.evaluate at t = 0.
        if kind == 0:  # paper: no parameters; v = (-s [cos wt, sin wt]) @ basis
            ms = -consts[0]
            w = consts[1]
            wt = w * 0.0
            c = math.cos(wt)
            sn = math.sin(wt)
            x0 = ms * c
            x1 = ms * sn
            msw = ms * w
            y0 = msw * -sn
            y1 = msw * c
            command_vel[b, 0] = x0 * 1.0 + x1 * 0.0
            command_acc[b, 0] = y0 * 1.0 + y1 * 0.0
            if d == 2:
                command_vel[b, 1] = x0 * 0.0 + x1 * 1.0
                command_acc[b, 1] = y0 * 0.0 + y1 * 1.0
            elif d == 3:
                h = math.sqrt(0.5)
                command_vel[b, 1] = x0 * 0.0 + x1 * h
                command_vel[b, 2] = x0 * 0.0 + x1 * h
                command_acc[b, 1] = y0 * 0.0 + y1 * h
                command_acc[b, 2] = y0 * 0.0 + y1 * h
        elif kind == 1:  # constant: speed * a Gaussian direction, or the fixed velocity
            if consts[2] != 0.0:
                for k in range(d):
                    tmp[k] = consts[3 + k]
            else:
                _box_muller(u, j, uc + 1, d + d % 2, g)
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    t1 = g[1] * g[1]
                if d > 2:
                    t2 = g[2] * g[2]
                norm = math.sqrt(_dot_short(g[0] * g[0], t1, t2, d))
                speed = consts[0] + (consts[1] - consts[0]) * u[j, uc]
                for k in range(d):
                    x = 1.0 if k == 0 else 0.0
                    if norm > 1e-9:
                        x = g[k] / norm
                    tmp[k] = speed * x
            for k in range(d):
                command_params[b, k] = tmp[k]
                command_vel[b, k] = tmp[k]
                command_acc[b, k] = 0.0
        elif kind == 2 or kind == 3:  # circle, lissajous: head, then the plane (u, w)
            s = consts[0] + (consts[1] - consts[0]) * u[j, uc]
            r = consts[2] + (consts[3] - consts[2]) * u[j, uc + 1]
            if kind == 2:
                sense = 1.0 if u[j, uc + 2] < 0.5 else -1.0
                om = s / r * sense
                phase = two_pi * u[j, uc + 3]
                c0 = uc + 4
            else:
                om = two_pi / r
                phase = two_pi * u[j, uc + 2]
                c0 = uc + 3
            tmp[0] = s
            tmp[1] = om
            tmp[2] = phase
            for k in range(2 * d):
                tmp[3 + k] = 0.0
            if d < 3:  # 1D: u = [1], w = [0]; 2D: the fixed plane
                tmp[3] = 1.0
                if d == 2:
                    tmp[6] = 1.0
            else:  # commands._planes: Gram-Schmidt on two Gaussian vectors
                _box_muller(u, j, c0, 6, g)
                na = math.sqrt(_dot_short(g[0] * g[0], g[1] * g[1], g[2] * g[2], 3))
                for k in range(3):
                    x = 1.0 if k == 0 else 0.0
                    if na > 1e-9:
                        x = g[k] / na
                    tmp[3 + k] = x
                a0 = tmp[3]
                a1 = tmp[4]
                a2 = tmp[5]
                dot = _dot_short(g[3] * a0, g[4] * a1, g[5] * a2, 3)
                b0 = g[3] - dot * a0
                b1 = g[4] - dot * a1
                b2 = g[5] - dot * a2
                # The fallback: a x e_z (a x e_x when a is along e_z), normalised (np.cross,
                # np.linalg.norm).
                e0 = 0.0
                e2 = 1.0
                if not abs(a2) < 0.9:
                    e0 = 1.0
                    e2 = 0.0
                e1 = 0.0
                f0 = a1 * e2 - a2 * e1
                f1 = a2 * e0 - a0 * e2
                f2 = a0 * e1 - a1 * e0
                nf = math.sqrt((0.0 + f0 * f0 + f1 * f1) + f2 * f2)
                f0 /= nf
                f1 /= nf
                f2 /= nf
                nb2 = math.sqrt(_dot_short(b0 * b0, b1 * b1, b2 * b2, 3))
                if nb2 > 1e-9:
                    tmp[6] = b0 / nb2
                    tmp[7] = b1 / nb2
                    tmp[8] = b2 / nb2
                else:
                    tmp[6] = f0
                    tmp[7] = f1
                    tmp[8] = f2
            for k in range(3 + 2 * d):
                command_params[b, k] = tmp[k]
            th = om * 0.0 + phase
            if kind == 2:
                c = math.cos(th)
                sn = math.sin(th)
                som = s * om
                for k in range(d):
                    uu = tmp[3 + k]
                    ww = tmp[3 + d + k]
                    command_vel[b, k] = s * (c * uu + sn * ww)
                    command_acc[b, k] = som * (c * ww - sn * uu)
            else:
                a = s / math.sqrt(2.0)
                c1 = math.cos(th)
                c2 = math.cos(2.0 * th)
                s1 = math.sin(th)
                s2 = math.sin(2.0 * th)
                aom = a * om
                for k in range(d):
                    uu = tmp[3 + k]
                    ww = tmp[3 + d + k]
                    command_vel[b, k] = a * (c1 * uu + c2 * ww)
                    command_acc[b, k] = aom * (-s1 * uu - 2.0 * s2 * ww)
        else:  # random_smooth: amplitudes, frequencies, phases, each (d, nc)
            dk = d * nc
            scale = consts[1] / math.sqrt(d)
            lo = consts[2]
            span = consts[3] - consts[2]
            for q in range(dk):
                amp = 0.2 + 0.8 * u[j, uc + q]
                if u[j, uc + dk + q] < 0.5:
                    amp = amp * 1.0
                else:
                    amp = amp * -1.0
                tmp[q] = amp
                tmp[dk + q] = lo + span * u[j, uc + 2 * dk + q]
                tmp[2 * dk + q] = two_pi * u[j, uc + 3 * dk + q]
            for k in range(d):
                for i in range(nc):
                    terms[i] = abs(tmp[k * nc + i])
                f = scale / _pairwise_sum(terms, 0, nc, stack, vals)
                for i in range(nc):
                    tmp[k * nc + i] = tmp[k * nc + i] * f
            for q in range(3 * dk):
                command_params[b, q] = tmp[q]
            for k in range(d):
                for i in range(nc):
                    q = k * nc + i
                    amp = tmp[q]
                    om = tmp[dk + q]
                    th = om * 0.0 + tmp[2 * dk + q]
                    terms[i] = amp * math.sin(th)
                    terms[nc + i] = amp * om * math.cos(th)
                command_vel[b, k] = _pairwise_sum(terms, 0, nc, stack, vals)
                command_acc[b, k] = _pairwise_sum(terms, nc, nc, stack, vals)

        # The start.
        if start_kind == 0:  # uniform points in balls: rows 0..N-1 robots, row N v_o
            _box_muller(u, j, 0, k_dir, g)
            inv_d = 1.0 / d
            for i in range(n + 1):
                x0 = g[i * d]
                t1 = 0.0
                t2 = 0.0
                if d > 1:
                    t1 = g[i * d + 1] * g[i * d + 1]
                if d > 2:
                    t2 = g[i * d + 2] * g[i * d + 2]
                norm = math.sqrt(_dot_short(x0 * x0, t1, t2, d))
                if not norm > 0.0:
                    norm = 1.0
                ur = u[j, k_dir + i]
                if d == 1:  # numpy's power: exponent 1 is the identity, 0.5 a square root
                    rad = ur
                elif d == 2:
                    rad = math.sqrt(ur)
                else:
                    rad = ur**inv_d
                for k in range(d):
                    ball = g[i * d + k] / norm * rad
                    if i < n:
                        robot_pos[b, i, k] = directions[i, k] * radius + pos_noise * ball
                    else:
                        object_vel[b, k] = vel_noise * ball
            for k in range(d):
                object_pos[b, k] = 0.0
        else:  # the paper's state
            for i in range(n):
                for k in range(d):
                    robot_pos[b, i, k] = start_consts[3 + i * d + k]
            for k in range(d):
                object_pos[b, k] = start_consts[3 + nd + k]
                object_vel[b, k] = 0.0
        time[b] = 0.0
        steps[b] = 0
        lost_steps[b] = 0

    # The outputs, read back from the state (as sim.observation()[idx] would).
    for j in range(m):
        b = rows[j]
        for i in range(n):
            x0 = robot_pos[b, i, 0] - object_pos[b, 0]
            t1 = 0.0
            t2 = 0.0
            if d > 1:
                x1 = robot_pos[b, i, 1] - object_pos[b, 1]
                t1 = x1 * x1
                if d > 2:
                    x2 = robot_pos[b, i, 2] - object_pos[b, 2]
                    t2 = x2 * x2
            pi = radius - math.sqrt(_dot_short(x0 * x0, t1, t2, d))
            if pi < 0.0:  # np.maximum(., 0.0): NaN stays NaN
                pi = 0.0
            pen[j, i] = pi
        sq0 = 0.0
        sq1 = 0.0
        sq2 = 0.0
        for k in range(d):
            e = object_vel[b, k] - command_vel[b, k]
            if k == 0:
                sq0 = e * e
            elif k == 1:
                sq1 = e * e
            else:
                sq2 = e * e
        err[j] = math.sqrt(_dot_short(sq0, sq1, sq2, d))
        # The sensed state (sim._Sensed): each sensor's array plus its sigma times
        # task.sensor_normals of the copy's key, the step and the sensor's stream.
        if sigma_robot_pos > 0.0:  # stream 0: robot_pos + position_noise * z
            base = _noise_base(noise_key[b], steps[b], 0)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    sensed[i * d + k] = robot_pos[b, i, k] + sigma_robot_pos * z[i * d + k]
        else:
            for i in range(n):
                for k in range(d):
                    sensed[i * d + k] = robot_pos[b, i, k]
        if sigma_object_vel > 0.0:  # stream 1: object_vel + velocity_noise * z
            base = _noise_base(noise_key[b], steps[b], 1)
            pairs = (d + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for k in range(d):
                sensed[nd + k] = object_vel[b, k] + sigma_object_vel * z[k]
        else:
            for k in range(d):
                sensed[nd + k] = object_vel[b, k]
        if sigma_robot_vel > 0.0:  # stream 2: robot_vel + velocity_noise * z
            base = _noise_base(noise_key[b], steps[b], 2)
            pairs = (nd + 1) // 2
            for p in range(pairs):
                zc, zs = _normal_pair(base, p, pairs)
                z[p] = zc
                z[pairs + p] = zs
            for i in range(n):
                for k in range(d):
                    sensed[nd + d + i * d + k] = robot_vel[b, i, k] + sigma_robot_vel * z[i * d + k]
        else:
            for i in range(n):
                for k in range(d):
                    sensed[nd + d + i * d + k] = robot_vel[b, i, k]
        # The observation row, task.OBSERVATION's fields in layout order.
        for i in range(n):
            for k in range(d):
                obs[j, i * d + k] = sensed[i * d + k] - object_pos[b, k]
        for k in range(d):
            obs[j, nd + k] = sensed[nd + k]  # object_vel
            obs[j, nd + d + k] = command_vel[b, k]  # command_vel
            obs[j, nd + 2 * d + k] = command_acc[b, k]  # command_acc
            obs[j, nd + 3 * d + k] = sensed[nd + k] - command_vel[b, k]  # tracking_error
        # The observation options' fields (task.active_fields), after the fixed ones.
        ot = nd + 4 * d
        for r in range(c_last_action):  # last_action
            for i in range(n):
                for k in range(d):
                    obs[j, ot + i * d + k] = last_actions[b, r, i, k]
            ot += nd
        if c_robot_vel > 0:  # robot_vel
            for i in range(n):
                for k in range(d):
                    obs[j, ot + i * d + k] = sensed[nd + d + i * d + k]
            ot += nd


# ---------------------------------------------------------------------------- host side
def act_into(sim, actions, out):
    """``TransportSim.act`` with the compiled kernel, writing into ``out`` (from
    ``TransportSim.step_buffers``) instead of new arrays: what the single env uses, where a
    step's allocations would be a third of its time. The arrays in ``out`` are overwritten by
    the next call; whoever hands them on copies them. A NaN or inf action raises
    ``NonFiniteActionError`` before anything moves.

    The kernel's call, generated from ``STATE_ARRAYS``, ``OUTPUT_ARRAYS`` and (for
    ``scenario_step``) ``SCENARIO_ARRAYS`` with the sim's scenario spec: written out, not
    unpacked from tuples (a call with ``*args`` cost the single env 0.45 us a step)."""
    params, kind, consts = sim._kernel_consts
    if sim._scenario is None:
        bad = sim._kernel(
            sim.robot_pos,
            sim.object_pos,
            sim.object_vel,
            sim.time,
            sim.steps,
            sim.lost_steps,
            sim.command_params,
            sim.command_vel,
            sim.command_acc,
            actions,
            params,
            kind,
            consts,
            out.obs,
            out.reward,
            out.terms,
            out.err,
            out.pen,
            out.code,
            out.terminated,
            out.truncated,
        )
    else:
        bad = sim._kernel(
            sim.robot_pos,
            sim.object_pos,
            sim.object_vel,
            sim.time,
            sim.steps,
            sim.lost_steps,
            sim.command_params,
            sim.command_vel,
            sim.command_acc,
            actions,
            params,
            kind,
            consts,
            out.obs,
            out.reward,
            out.terms,
            out.err,
            out.pen,
            out.code,
            out.terminated,
            out.truncated,
            sim.episode_contact_gain,
            sim.episode_speed_scale,
            sim.episode_action_delay,
            sim.action_history,
            sim.episode_failure,
            sim.episode_force_amplitude,
            sim.episode_force_phase,
            sim.episode_noise_key,
            sim.last_actions,
            sim.robot_vel,
            sim._scenario,
        )
    if bad >= 0:
        from cotransport_env.sim import NonFiniteActionError

        raise NonFiniteActionError(np.flatnonzero(~np.isfinite(actions).all(axis=1)))


def info_row_from(sim, index, out):
    """``TransportSim.info_row`` after ``TransportSim.act_into``, read from the kernel's
    outputs ``out`` (``sim.StepBuffers``): the same keys, in the same order, with the same
    values (``tests/test_compiled_envs.py``)."""
    code = int(out.code[index])
    r_tracking, r_action, r_penetration, r_termination = out.terms[index].tolist()
    return {
        'tracking_error': float(out.err[index]),
        'object_position': sim.object_pos[index].copy(),
        'object_velocity': sim.object_vel[index].copy(),
        'command_velocity': sim.command_vel[index].copy(),
        'command_acceleration': sim.command_acc[index].copy(),
        'penetration': out.pen[index].copy(),
        'time': float(sim.time[index]),
        'termination_reason': TERMINATION_REASONS[code - 1] if code else "",
        'termination_code': code,
        'reward_tracking': r_tracking,
        'reward_action': r_action,
        'reward_penetration': r_penetration,
        'reward_termination': r_termination,
    }
