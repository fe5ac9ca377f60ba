"""The policy files of a run folder: ``policy_<tag>.npz`` and ``normalization_<tag>.npz``
(data only: every trainer writes them through :func:`write_export`, every reader goes through
:func:`read_policy` and :func:`read_normalization`; nothing here imports a training library)."""

from __future__ import annotations

import json
import math
import re
import secrets
import zipfile
from pathlib import Path

import numpy as np

from training.runs.files import atomic_write_npz
from training.runs.record import (
    FORMAT_VERSION,
    LSTM_POLICY,
    SQUASHED_GAUSSIAN_POLICY,
    STAMP_KEY,
    TAGS,
    TANH_NORMAL_ACTIVATIONS,
    TANH_NORMAL_POLICY,
    is_finite_number,
)


# --------------------------------------------------------------------------- policy files
def policy_path(run_dir: str | Path, tag: str) -> Path:
    return Path(run_dir) / f"policy_{check_tag(tag)}.npz"


def normalization_path(run_dir: str | Path, tag: str) -> Path:
    return Path(run_dir) / f"normalization_{check_tag(tag)}.npz"


def check_tag(tag: str) -> str:
    if tag not in TAGS:
        raise ValueError(f"tag must be one of {TAGS}, got {tag!r}")
    return tag


#: The largest observation clip a statistics file may hold (normalised entries stay in it).
MAX_CLIP_OBS = 1e4
#: The largest array a policy file may declare (a 1024 x 1024 float64 layer is 8 MiB), and the
#: largest sum of a file's arrays: checked from the headers, before any data is read.
MAX_ARRAY_BYTES = 32 * 2**20
MAX_FILE_BYTES = 128 * 2**20
#: The arrays each file may hold (names as ``np.savez`` writes them).
POLICY_ARRAY_RE = re.compile(
    r"hidden_\d{1,3}_(weight|bias)|(output|action)_(weight|bias)|log_std|action_(low|high)"
    r"|lstm_\d_(weight|bias)_(ih|hh)|architecture|" + STAMP_KEY
)
#: The largest LSTM a recurrent policy file may declare (:class:`LstmActor`): layers, and
#: hidden units per layer (a 1024-unit layer's ``weight_hh`` is 16 MiB of float32, inside
#: :data:`MAX_ARRAY_BYTES`).
MAX_LSTM_LAYERS = 4
MAX_LSTM_HIDDEN = 1024
#: The arrays of LSTM layer ``k``: ``lstm_<k>_<name>``, torch.nn.LSTM's ``<name>_l<k>``.
LSTM_ARRAYS = ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
NORMALIZATION_ARRAY_RE = re.compile(
    r"norm_(obs|reward)|clip_(obs|reward)|epsilon|gamma|(obs|ret)_(mean|var|count)|" + STAMP_KEY
)


def _npz_headers(path: Path, names: re.Pattern) -> None:
    """Check an ``.npz`` from its members' ``.npy`` headers alone (names, dtypes, declared
    sizes): ``ValueError`` for an unknown name, an object or other non-plain dtype, an array
    above :data:`MAX_ARRAY_BYTES` or a file above :data:`MAX_FILE_BYTES` (a small compressed
    file can declare gigabytes of zeros); nothing is decompressed beyond the headers."""
    total = 0
    with zipfile.ZipFile(path) as z:
        members = z.infolist()
        if len(members) > 256:
            raise ValueError(f"{len(members)} members (an export has at most a few dozen)")
        for info in members:
            name = info.filename.removesuffix(".npy")
            if not info.filename.endswith(".npy") or not names.fullmatch(name):
                raise ValueError(f"unexpected member {info.filename!r}")
            with z.open(info) as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f"{name}: .npy format {version} (plain arrays use 1.0/2.0)")
            if dtype.hasobject or dtype.kind not in "biufU" or dtype.fields is not None:
                raise ValueError(f"{name}: dtype {dtype} is not a plain number or string")
            size = dtype.itemsize * math.prod(shape)
            if size > MAX_ARRAY_BYTES:
                raise ValueError(
                    f"{name}: declares {shape} {dtype} ({size / 2**20:.0f} MiB), above the "
                    f"{MAX_ARRAY_BYTES // 2**20} MiB an array of a policy file may hold"
                )
            total += size
    if total > MAX_FILE_BYTES:
        raise ValueError(
            f"declares {total / 2**20:.0f} MiB of arrays, above {MAX_FILE_BYTES // 2**20} MiB"
        )


def _load_npz(path: Path, what: str, names: re.Pattern) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ValueError(f"{path} is missing ({what})")
    try:
        _npz_headers(path, names)
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ValueError("not an .npz archive")
            return {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile, OSError, ValueError (object arrays), EOFError...
        raise ValueError(f"{path} cannot be read as plain .npz data ({what}): {exc}") from None


def _read_stamp(data: dict[str, np.ndarray], source) -> dict:
    """The ``export_stamp`` of one file's arrays; ``ValueError`` naming ``source``."""
    a = data.get(STAMP_KEY)
    if a is None:
        raise ValueError(
            f"{source}: no {STAMP_KEY} (written before a policy and its statistics were "
            "stamped as one export): export the run again (training.trainers.sb3.export.export_policy, from "
            "its own SB3 zip and VecNormalize) or retrain it"
        )
    try:
        if a.dtype.kind != "U" or a.shape != ():
            raise ValueError("not a string")
        stamp = json.loads(str(a))
        steps, export_id = stamp["num_timesteps"], stamp["export_id"]
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(
            f"{source}: {STAMP_KEY} must be a JSON object with num_timesteps and export_id ({exc})"
        ) from None
    if set(stamp) != {"num_timesteps", "export_id"} or not (
        isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0
        and isinstance(export_id, str) and export_id
    ):  # fmt: skip
        raise ValueError(f"{source}: bad {STAMP_KEY} {stamp!r}")
    return stamp


def read_architecture(data: dict[str, np.ndarray], source) -> dict:
    """The ``architecture`` JSON object of a policy file's arrays; ``ValueError`` naming
    ``source`` if it is missing or not a JSON object."""
    if "architecture" not in data:
        raise ValueError(f"{source}: no architecture")
    try:
        arch = json.loads(str(data["architecture"]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: architecture is not JSON: {exc}") from None
    if not isinstance(arch, dict):
        raise ValueError(f"{source}: architecture is not a JSON object")
    return arch


def _float_array(data: dict[str, np.ndarray], key: str, shape: tuple, source) -> np.ndarray:
    """``data[key]`` as float32, checked: a finite float array of exactly ``shape``."""
    a = data[key]
    if a.dtype.kind != "f" or a.shape != shape:
        raise ValueError(
            f"{source}: {key} must be a float array of shape {shape}, got {a.dtype} {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{source}: {key} holds NaN or infinity")
    return a.astype(np.float32)


def _whole(value, low: int, high: int | None = None) -> bool:
    return (isinstance(value, int) and not isinstance(value, bool) and value >= low
            and (high is None or value <= high))  # fmt: skip


class MlpActor:
    """A policy network of a run in numpy, float32 like the torch original. Two
    architectures (the ``policy`` key of the file's ``architecture`` JSON):

    - ``"MlpPolicy"`` (SB3's, and RLlib's PPO export): ``tanh`` hidden layers, a linear mean,
      a state-independent ``log_std``; actions are the mean (or a Gaussian sample) clipped
      to the action bounds.
    - ``"TanhNormalMlp"`` (:data:`TANH_NORMAL_POLICY`; BenchMARL's and TorchRL's continuous
      actors): hidden layers (``tanh`` or ``relu``), then a linear layer to ``2 * m`` outputs
      split into ``loc`` and ``s``; ``scale = max(softplus(s + scale_shift) + scale_min,
      scale_lb)`` (tensordict's ``NormalParamExtractor`` with ``biased_softplus``); the action
      is ``mid + half * clip(tanh(u), -(1 - eps), 1 - eps)`` with ``u = loc`` (deterministic:
      TorchRL's ``TanhNormal.deterministic_sample``) or ``u = loc + scale * N(0, 1)`` (a
      sample), ``mid``/``half`` the centre and half-width of ``[action_low, action_high]``.
      Arrays: ``hidden_<k>_weight``/``_bias``, ``output_weight`` ``(2m, h)``, ``output_bias``,
      ``action_low``, ``action_high``.
    - ``"SquashedGaussianMlp"`` (:data:`SQUASHED_GAUSSIAN_POLICY`; SAC's actor, from
      stable-baselines3): hidden layers (``relu`` or ``tanh``), then the mean ``mu`` and
      ``log_std`` heads, stored stacked as ``output_weight`` ``(2m, h)`` (``mu``'s rows first)
      and ``output_bias``; ``std = exp(clip(log_std, log_std_min, log_std_max))`` (the
      architecture's keys: SB3's ``LOG_STD_MIN``/``LOG_STD_MAX``, -20 and 2); the action is
      ``mid + half * tanh(u)`` with ``u = mu`` (deterministic: SB3's ``predict``,
      ``unscale_action(tanh(mu))``) or ``u = mu + std * N(0, 1)`` (a sample of SB3's
      ``SquashedDiagGaussianDistribution``). Arrays as ``TanhNormalMlp``'s.

    A feed-forward policy: :meth:`act` maps observations to actions (no state); the recurrent
    one is :class:`LstmActor`.
    """

    #: Whether the policy carries a hidden state (:class:`LstmActor`).
    recurrent = False

    def __init__(self, hidden, action, log_std, low, high, architecture: dict,
                 stamp: dict | None = None, scale=None):  # fmt: skip
        self.stamp = stamp  # the export_stamp of its file (check_same_export)
        self.hidden = hidden  # [(W, b)], W of shape (out, in) as in torch.nn.Linear
        self.action = action  # (W, b) of the output layer
        self.log_std = log_std  # MlpPolicy only (None for TanhNormalMlp)
        self.std = None if log_std is None else np.exp(log_std)
        self.low, self.high = low, high
        self.architecture = architecture
        self.policy = architecture.get("policy", "MlpPolicy")
        self.obs_size = int(architecture["obs_size"])
        self.action_size = int(architecture["action_size"])
        self._activation = np.tanh
        if architecture.get("activation") == "relu":
            self._activation = _relu
        # TanhNormalMlp: (shift, min, lower bound) of the scale; SquashedGaussianMlp: (log_std
        # min, max); both: the tanh's clamp, the bounds' centre and half-width
        self._scale = scale
        if self.policy in (TANH_NORMAL_POLICY, SQUASHED_GAUSSIAN_POLICY):
            eps = architecture.get("tanh_eps", 0.0)
            self._lim = np.float32(1.0 - eps)
            self._mid = ((high + low) / 2).astype(np.float32)
            self._half = ((high - low) / 2).astype(np.float32)

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source) -> MlpActor:
        """Check ``data`` (the arrays of a ``policy_<tag>.npz``) and build the actor;
        ``ValueError`` naming ``source`` on anything inconsistent."""

        def fail(msg):
            raise ValueError(f"{source}: {msg}")

        arch = read_architecture(data, source)
        kind = arch.get("policy")
        if kind == LSTM_POLICY:
            fail(
                f"a recurrent policy ({LSTM_POLICY}: an LSTM whose hidden state is carried "
                "from step to step), where a feed-forward policy (MlpPolicy, "
                f"{TANH_NORMAL_POLICY} or {SQUASHED_GAUSSIAN_POLICY}) is expected"
            )
        squashed = kind == SQUASHED_GAUSSIAN_POLICY
        tanh_normal = kind == TANH_NORMAL_POLICY or squashed  # two heads of size m, a tanh
        if tanh_normal:
            checks = {
                "format_version": FORMAT_VERSION,
                "distribution": "squashed_gaussian" if squashed else "tanh_normal",
                "output": "tanh_affine",
            }
            if arch.get("activation") not in TANH_NORMAL_ACTIVATIONS:
                fail(
                    f"unsupported architecture: activation = {arch.get('activation')!r} "
                    f"(supported: {list(TANH_NORMAL_ACTIVATIONS)})"
                )
        else:
            checks = {
                "format_version": FORMAT_VERSION,
                "policy": "MlpPolicy",
                "activation": "tanh",
                "distribution": "diag_gaussian",
                "output": "clip",
            }
        for key, want in checks.items():
            if arch.get(key) != want:
                fail(f"unsupported architecture: {key} = {arch.get(key)!r} (supported: {want!r})")
        net = arch.get("net_arch_pi")
        sizes = [arch.get("obs_size"), *(net if isinstance(net, list) else [None])]
        sizes.append(arch.get("action_size"))
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in sizes):
            fail(f"bad sizes in architecture: net_arch_pi {net!r}, obs/action sizes")
        expected = {f"hidden_{k}_{p}" for k in range(len(net)) for p in ("weight", "bias")}
        if tanh_normal:
            expected |= {"output_weight", "output_bias", "action_low", "action_high"}
        else:
            expected |= {"action_weight", "action_bias", "log_std", "action_low", "action_high"}
        expected.add("architecture")
        stamp = _read_stamp(data, source)
        expected.add(STAMP_KEY)
        if set(data) != expected:
            fail(
                f"arrays {sorted(set(data) - expected)} unexpected, {sorted(expected - set(data))} "
                "missing"
            )

        def arr(key, shape):
            return _float_array(data, key, shape, source)

        layers = []
        for k in range(len(net)):
            layers.append(
                (
                    arr(f"hidden_{k}_weight", (sizes[k + 1], sizes[k])),
                    arr(f"hidden_{k}_bias", (sizes[k + 1],)),
                )
            )
        m = sizes[-1]
        low, high = arr("action_low", (m,)), arr("action_high", (m,))
        if not np.all(low < high):
            fail("action_low must be below action_high")
        if not tanh_normal:
            action = (arr("action_weight", (m, sizes[-2])), arr("action_bias", (m,)))
            return cls(layers, action, arr("log_std", (m,)), low, high, arch, stamp)
        output = (arr("output_weight", (2 * m, sizes[-2])), arr("output_bias", (2 * m,)))
        if squashed:
            bounds = [arch.get("log_std_min"), arch.get("log_std_max")]
            if not (
                all(is_finite_number(v) for v in bounds) and -30 <= bounds[0] < bounds[1] <= 10
            ):
                fail(
                    "architecture: log_std_min and log_std_max must be finite numbers with "
                    f"-30 <= log_std_min < log_std_max <= 10 (SB3's: -20 and 2), got {bounds!r}"
                )
            return cls(layers, output, None, low, high, arch, stamp,
                       scale=tuple(np.float32(v) for v in bounds))  # fmt: skip
        scale = []
        for key, lowest in (("scale_shift", -math.inf), ("scale_min", 0.0), ("scale_lb", 0.0)):
            v = arch.get(key)
            if not (is_finite_number(v) and v >= lowest):
                fail(f"architecture: {key} must be a finite number >= {lowest}, got {v!r}")
            scale.append(np.float32(v))
        eps = arch.get("tanh_eps")
        if not (is_finite_number(eps) and 0.0 <= eps < 1.0):
            fail(f"architecture: tanh_eps must be a number in [0, 1), got {eps!r}")
        return cls(layers, output, None, low, high, arch, stamp, scale=tuple(scale))

    def _features(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        for w, b in self.hidden:
            x = self._activation(x @ w.T + b)
        w, b = self.action
        return x @ w.T + b

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """For ``(B, obs_size)`` inputs: the Gaussian's mean (the network output, unclipped;
        for ``TanhNormalMlp`` the location ``loc`` before the tanh)."""
        out = self._features(obs)
        return out[..., : self.action_size] if self._scale is not None else out

    def loc_scale(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``TanhNormalMlp`` and ``SquashedGaussianMlp``: the Normal's ``loc`` and ``scale``
        before the tanh."""
        if self._scale is None:
            raise ValueError(
                f"loc_scale is defined for {TANH_NORMAL_POLICY} and {SQUASHED_GAUSSIAN_POLICY} only"
            )
        out = self._features(obs)
        loc, s = out[..., : self.action_size], out[..., self.action_size :]
        if self.policy == SQUASHED_GAUSSIAN_POLICY:
            lo, hi = self._scale
            return loc, np.exp(np.clip(s, lo, hi)).astype(np.float32)
        shift, smin, lb = self._scale
        scale = np.logaddexp(np.float32(0), s + shift).astype(np.float32) + smin
        return loc, np.maximum(scale, lb)

    def act(self, obs: np.ndarray, deterministic: bool = True, rng=None) -> np.ndarray:
        """The policy's action for ``(B, obs_size)`` inputs. ``MlpPolicy``: SB3's ``predict``
        for a Box action space, the mean (or a sample, mean + ``exp(log_std)`` times standard
        normals from ``rng``) clipped to the action bounds. ``TanhNormalMlp`` and
        ``SquashedGaussianMlp``: the tanh of the location (or of a sample of the Normal) mapped
        onto the bounds (class docstring)."""
        if not deterministic and rng is None:
            raise ValueError("stochastic actions need a generator (rng)")
        if self._scale is not None:
            loc, scale = self.loc_scale(obs)
            if not deterministic:
                loc = loc + scale * rng.standard_normal(loc.shape).astype(np.float32)
            t = np.clip(np.tanh(loc), -self._lim, self._lim)
            return self._mid + self._half * t
        mu = self.mean(obs)
        if not deterministic:
            mu = mu + self.std * rng.standard_normal(mu.shape).astype(np.float32)
        return np.clip(mu, self.low, self.high)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # 1 / (1 + exp(-x)) without exp's overflow for large -x (the same function)
    return np.float32(0.5) * (np.float32(1) + np.tanh(np.float32(0.5) * x))


class LstmActor:
    """sb3-contrib's ``MlpLstmPolicy`` actor (``RecurrentPPO``, architecture ``policy``
    :data:`~training.runs.record.LSTM_POLICY`) in numpy, float32 like the torch original.

    ``layers`` LSTM layers of ``H`` hidden units (``torch.nn.LSTM``, one direction, biases, no
    projection) read the normalised observation; layer ``k`` maps its input ``x`` (the
    observation for ``k = 0``, else the new ``h`` of layer ``k - 1``) and its state ``(h, c)``
    to a new state::

        z = W_ih x + b_ih + W_hh h + b_hh        # 4H entries: gates i, f, g, o (torch's order)
        i, f, o = sigmoid(z_i), sigmoid(z_f), sigmoid(z_o);  g = tanh(z_g)
        c' = f * c + i * g;  h' = o * tanh(c')

    and the last layer's ``h'`` goes through an ``MlpPolicy`` head (:class:`MlpActor`:
    ``tanh`` layers ``net_arch_pi``, a linear mean, ``log_std``, clipping to the bounds).

    The state is ``(h, c)``, each ``(layers, batch, H)`` as sb3-contrib's ``predict`` returns
    it; ``None`` is all zeros, and rows where ``episode_start`` is true start from zeros (as
    sb3-contrib resets them). Arrays: ``lstm_<k>_weight_ih`` ``(4H, in)``,
    ``lstm_<k>_weight_hh`` ``(4H, H)``, ``lstm_<k>_bias_ih`` and ``lstm_<k>_bias_hh`` ``(4H,)``
    (torch's ``weight_ih_l<k>`` ...), and the head's (``hidden_<k>_weight``/``_bias``,
    ``action_weight``/``_bias``, ``log_std``, ``action_low``/``_high``).
    """

    recurrent = True

    def __init__(self, lstm, head: MlpActor, architecture: dict):
        self.lstm = lstm  # [(W_ih, W_hh, b_ih + b_hh)] per layer
        self.head = head
        self.architecture = architecture
        self.policy = LSTM_POLICY
        self.stamp = head.stamp
        self.obs_size = int(architecture["obs_size"])
        self.action_size = head.action_size
        self.hidden_size = int(architecture["lstm_hidden_size"])
        self.layers = len(lstm)
        self.log_std, self.std = head.log_std, head.std
        self.low, self.high = head.low, head.high

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source) -> LstmActor:
        """Check ``data`` (the arrays of a recurrent ``policy_<tag>.npz``) and build the actor;
        ``ValueError`` naming ``source`` on anything inconsistent."""

        def fail(msg):
            raise ValueError(f"{source}: {msg}")

        arch = read_architecture(data, source)
        if arch.get("policy") != LSTM_POLICY:
            fail(
                f"a feed-forward policy (architecture policy {arch.get('policy', 'MlpPolicy')!r})"
                f", where a recurrent one ({LSTM_POLICY}) is expected"
            )
        checks = {"format_version": FORMAT_VERSION, "activation": "tanh",
                  "distribution": "diag_gaussian", "output": "clip", "state_reset": "zeros"}  # fmt: skip
        for key, want in checks.items():
            if arch.get(key) != want:
                fail(f"unsupported architecture: {key} = {arch.get(key)!r} (supported: {want!r})")
        hidden, n_layers = arch.get("lstm_hidden_size"), arch.get("lstm_layers")
        obs_size = arch.get("obs_size")
        if not (_whole(hidden, 1, MAX_LSTM_HIDDEN) and _whole(n_layers, 1, MAX_LSTM_LAYERS)
                and _whole(obs_size, 1)):  # fmt: skip
            fail(
                f"bad sizes in architecture: lstm_hidden_size {hidden!r} (1..{MAX_LSTM_HIDDEN}), "
                f"lstm_layers {n_layers!r} (1..{MAX_LSTM_LAYERS}), obs_size {obs_size!r} (>= 1)"
            )
        expected = {f"lstm_{k}_{name}" for k in range(n_layers) for name in LSTM_ARRAYS}
        found = {key for key in data if key.startswith("lstm_")}
        if found != expected:
            fail(
                f"LSTM arrays {sorted(found - expected)} unexpected, "
                f"{sorted(expected - found)} missing (an LSTM of {n_layers} layer(s))"
            )
        lstm = []
        for k in range(n_layers):
            size_in = obs_size if k == 0 else hidden
            w_ih = _float_array(data, f"lstm_{k}_weight_ih", (4 * hidden, size_in), source)
            w_hh = _float_array(data, f"lstm_{k}_weight_hh", (4 * hidden, hidden), source)
            b_ih = _float_array(data, f"lstm_{k}_bias_ih", (4 * hidden,), source)
            b_hh = _float_array(data, f"lstm_{k}_bias_hh", (4 * hidden,), source)
            lstm.append((w_ih, w_hh, b_ih + b_hh))
        # The head is an MlpPolicy on the LSTM's output: checked by MlpActor's reader.
        head_arch = {key: arch.get(key) for key in
                     ("format_version", "net_arch_pi", "activation", "action_size",
                      "distribution", "output")}  # fmt: skip
        head_arch.update(policy="MlpPolicy", obs_size=hidden)
        head_data = {key: value for key, value in data.items() if key not in expected}
        head_data["architecture"] = np.array(json.dumps(head_arch))
        head = MlpActor.from_arrays(head_data, f"{source} (the network on the LSTM's output)")
        return cls(lstm, head, arch)

    def initial_state(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """All-zero ``(h, c)`` for ``batch`` rows (what an episode starts from)."""
        shape = (self.layers, batch, self.hidden_size)
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)

    def check_state(self, state, batch: int, episode_start=None):
        """``state`` (``None`` or ``(h, c)``) as float32 copies, zero in the rows where
        ``episode_start`` (``None`` or ``batch`` booleans) is true; ``ValueError`` saying
        which shapes are expected."""
        want = (self.layers, batch, self.hidden_size)
        if state is None:
            h, c = self.initial_state(batch)
        else:
            if not (isinstance(state, tuple | list) and len(state) == 2):
                raise ValueError(
                    f"the recurrent policy's state must be None or (h, c), two arrays of shape "
                    f"{want} (layers, batch, hidden), got {type(state).__name__}"
                )
            h, c = (np.array(x, dtype=np.float32) for x in state)
            if h.shape != want or c.shape != want:
                raise ValueError(
                    f"the recurrent policy's state (h, c) must be two arrays of shape {want} "
                    f"(layers, batch, hidden), got {h.shape} and {c.shape}"
                )
            if not (np.all(np.isfinite(h)) and np.all(np.isfinite(c))):
                raise ValueError("the recurrent policy's state (h, c) holds NaN or infinity")
        if episode_start is not None:
            start = np.asarray(episode_start)
            if start.size != batch or start.dtype.kind not in "biuf":
                raise ValueError(
                    f"episode_start must be None or {batch} booleans (one per observation), "
                    f"got {start.dtype} of shape {start.shape}"
                )
            start = start.reshape(batch).astype(bool)
            h[:, start] = 0.0
            c[:, start] = 0.0
        return h, c

    def step(self, obs: np.ndarray, state) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """One step of the LSTM for ``(B, obs_size)`` normalised inputs and a checked state
        (:meth:`check_state`): the last layer's new ``h`` ``(B, H)`` and the new state."""
        x = np.asarray(obs, dtype=np.float32)
        h_in, c_in = state
        hs, cs = [], []
        n = self.hidden_size
        for k, (w_ih, w_hh, b) in enumerate(self.lstm):
            z = x @ w_ih.T + h_in[k] @ w_hh.T + b
            i, f = _sigmoid(z[:, :n]), _sigmoid(z[:, n : 2 * n])
            g, o = np.tanh(z[:, 2 * n : 3 * n]), _sigmoid(z[:, 3 * n :])
            c = f * c_in[k] + i * g
            x = o * np.tanh(c)
            hs.append(x)
            cs.append(c)
        return x, (np.stack(hs), np.stack(cs))

    def act(self, obs: np.ndarray, state=None, episode_start=None, deterministic: bool = True,
            rng=None) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:  # fmt: skip
        """The actions for ``(B, obs_size)`` normalised inputs and the new state:
        sb3-contrib's ``predict(obs, state, episode_start, deterministic)`` for a Box action
        space (the mean, or a Gaussian sample from ``rng``, clipped to the bounds)."""
        if not deterministic and rng is None:
            raise ValueError("stochastic actions need a generator (rng)")
        x = np.asarray(obs, dtype=np.float32)
        latent, new = self.step(x, self.check_state(state, x.shape[0], episode_start))
        return self.head.act(latent, deterministic, rng), new


def actor_from_arrays(data: dict[str, np.ndarray], source) -> MlpActor | LstmActor:
    """The actor a policy file's arrays describe: :class:`LstmActor` for the recurrent
    architecture, else :class:`MlpActor` (``ValueError`` naming ``source`` as there)."""
    if read_architecture(data, source).get("policy") == LSTM_POLICY:
        return LstmActor.from_arrays(data, source)
    return MlpActor.from_arrays(data, source)


class ObsNormalization:
    """``VecNormalize``'s observation normalisation: ``clip((obs - mean) / sqrt(var + eps),
    -clip_obs, clip_obs)`` in float64, returned as float32 (as SB3 does)."""

    def __init__(self, mean=None, var=None, clip_obs: float = 10.0, epsilon: float = 1e-8,
                 stamp: dict | None = None):  # fmt: skip
        self.stamp = stamp  # the export_stamp of its file (check_same_export)
        self.mean, self.var = mean, var
        self.clip_obs, self.epsilon = clip_obs, epsilon
        self.scale = None if var is None else np.sqrt(var + epsilon)

    @property
    def size(self) -> int | None:
        return None if self.mean is None else self.mean.shape[0]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if self.mean is None:
            return obs.astype(np.float32)
        return np.clip((obs - self.mean) / self.scale, -self.clip_obs, self.clip_obs).astype(
            np.float32
        )

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source) -> ObsNormalization:
        def fail(msg):
            raise ValueError(f"{source}: {msg}")

        stamp = _read_stamp(data, source)
        norm = data.get("norm_obs")
        if norm is None or norm.shape != () or norm.dtype != bool:
            fail("norm_obs must be a boolean")
        if not bool(norm):
            return cls(stamp=stamp)

        def scalar(key, low, high):
            a = data.get(key)
            if a is None or a.shape != () or a.dtype.kind != "f":
                fail(f"{key} must be a float scalar")
            v = float(a)
            if not (math.isfinite(v) and low <= v <= high):
                fail(f"{key} must lie in [{low:g}, {high:g}], got {v}")
            return v

        mean, var = data.get("obs_mean"), data.get("obs_var")
        for key, a in (("obs_mean", mean), ("obs_var", var)):
            if a is None or a.ndim != 1 or a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                fail(f"{key} must be a finite 1-D float array")
        if mean.shape != var.shape or np.any(var < 0):
            fail("obs_mean and obs_var must have one shape, obs_var >= 0")
        # Bounds that keep a normalised observation far inside float32 (SB3's defaults: 10 and
        # 1e-8): a clip of 1e300 over a variance 0 with epsilon 1e-300 overflows the actor.
        return cls(mean.astype(np.float64), var.astype(np.float64),
                   scalar("clip_obs", 1e-3, MAX_CLIP_OBS), scalar("epsilon", 1e-12, 1.0),
                   stamp)  # fmt: skip


def read_policy(run_dir: str | Path, tag: str = "best") -> MlpActor | LstmActor:
    """The actor of ``policy_<tag>.npz`` (plain arrays only; ``ValueError`` naming the file
    if it is missing, unreadable or not an architecture this loader runs): an
    :class:`LstmActor` for a recurrent policy, else an :class:`MlpActor`."""
    path = policy_path(run_dir, tag)
    return actor_from_arrays(_load_npz(path, f"the run's {tag} policy", POLICY_ARRAY_RE), path)


def read_normalization(run_dir: str | Path, tag: str = "best") -> ObsNormalization:
    """The observation normalisation of ``normalization_<tag>.npz``."""
    path = normalization_path(run_dir, tag)
    return ObsNormalization.from_arrays(
        _load_npz(path, f"the {tag} policy's statistics", NORMALIZATION_ARRAY_RE), path
    )


def check_same_export(
    run_dir: str | Path, tag: str, actor: MlpActor | LstmActor, normalize: ObsNormalization
) -> None:
    """``ValueError`` naming both files unless ``actor`` (read from ``policy_<tag>.npz``) and
    ``normalize`` (from ``normalization_<tag>.npz``) carry the same ``export_stamp``, i.e.
    were written by one :func:`write_export` call (not a new policy with the statistics of
    an older export, as a read during training can see)."""
    p, n = policy_path(run_dir, tag), normalization_path(run_dir, tag)
    for path, stamp in ((p, actor.stamp), (n, normalize.stamp)):
        if stamp is None:
            raise ValueError(f"{path}: no {STAMP_KEY}, so it cannot be paired with {p} / {n}")
    if actor.stamp != normalize.stamp:
        raise ValueError(
            f"{p} (export {actor.stamp}) and {n} (export {normalize.stamp}) are not from the same "
            "export: the policy and its statistics do not belong together (was the run being "
            "written, e.g. by a training still running? load it again once it is done)"
        )


# --------------------------------------------------------------------------- the writer side
#: What ``normalization_<tag>.npz`` holds for a policy trained without observation
#: normalisation (RLlib's and BenchMARL's runs), before the stamp.
NO_NORMALIZATION = {"norm_obs": np.array(False), "norm_reward": np.array(False)}


def new_stamp(num_timesteps) -> np.ndarray:
    """A fresh ``export_stamp`` (a JSON string array): ``num_timesteps`` and a random
    ``export_id``. ``ValueError`` unless ``num_timesteps`` is an int >= 0."""
    if (
        isinstance(num_timesteps, bool)
        or not isinstance(num_timesteps, int | np.integer)
        or num_timesteps < 0
    ):
        raise ValueError(f"num_timesteps must be an int >= 0, got {num_timesteps!r}")
    stamp = {"num_timesteps": int(num_timesteps), "export_id": secrets.token_hex(8)}
    return np.array(json.dumps(stamp))


def stamped_export(
    actor_arrays: dict, norm_arrays: dict | None, num_timesteps, source: str
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The two files' arrays of one export, as every trainer makes them: the actor's arrays
    (:class:`MlpActor`'s or :class:`LstmActor`'s format) and the statistics (``None``: no normalisation) with one new
    stamp in both, checked by reading them back (``ValueError`` naming ``source`` if they do not
    describe an architecture this module runs)."""
    stamp = new_stamp(num_timesteps)
    arrays = {k: np.asarray(v) for k, v in actor_arrays.items()}
    norm = dict(NO_NORMALIZATION if norm_arrays is None else norm_arrays)
    arrays[STAMP_KEY] = norm[STAMP_KEY] = stamp
    actor_from_arrays(arrays, source)
    ObsNormalization.from_arrays(norm, source)
    return arrays, norm


def write_export(out_dir: str | Path, tag: str, arrays: dict, norm: dict) -> tuple[Path, Path]:
    """Write one export (from :func:`stamped_export`) as ``policy_<tag>.npz`` and
    ``normalization_<tag>.npz``, atomically; returns the two paths."""
    tag = check_tag(tag)
    if (
        STAMP_KEY not in arrays
        or STAMP_KEY not in norm
        or str(arrays[STAMP_KEY]) != str(norm[STAMP_KEY])
    ):
        raise ValueError("write_export: the policy and its statistics must carry one export stamp")
    p, n = policy_path(out_dir, tag), normalization_path(out_dir, tag)
    atomic_write_npz(p, **arrays)
    atomic_write_npz(n, **norm)
    return p, n
