"""The tuned QP gains files: where the checked-in ones live and the one reader.

``training.gain_search`` writes them (its whole result: ``control_dt``, ``velocity_gain``,
``position_gain``, the search table); ``training.compare`` (the tuned baseline's row) and
``training.train_ppo`` (the residual mode's base controller) read them with
:func:`read_gains`, the checked-in ``training/configs/tuned_gains*.json``
(:func:`tuned_gains_path`) unless a file is given.
"""

from __future__ import annotations

from pathlib import Path

from training import CONFIG_DIR
from training.cli import finite_number, read_json_object

__all__ = ["DEFAULT_CONTROL_DT", "GAIN_KEYS", "read_gains", "tuned_gains_path"]

#: The gains a file must hold (``QPController`` keywords).
GAIN_KEYS = ("velocity_gain", "position_gain")
#: The control period of ``tuned_gains.json`` (other periods: ``tuned_gains_dt<dt>.json``),
#: and the one :func:`read_gains` assumes when given none.
DEFAULT_CONTROL_DT = 0.05


def tuned_gains_path(control_dt: float) -> Path:
    """Where the checked-in tuned gains for ``control_dt`` live (``training/configs/``).

    >>> tuned_gains_path(0.05).name, tuned_gains_path(0.01).name
    ('tuned_gains.json', 'tuned_gains_dt0.01.json')
    """
    if control_dt == DEFAULT_CONTROL_DT:
        name = "tuned_gains.json"
    else:
        name = f"tuned_gains_dt{control_dt:g}.json"
    return CONFIG_DIR / name


def read_gains(path: Path | None, control_dt: float | None = None) -> dict[str, float]:
    """``velocity_gain``/``position_gain`` from a gains JSON ``path`` (``None``: the checked-in
    tuned gains for ``control_dt``, default :data:`DEFAULT_CONTROL_DT`), as floats.

    ``ValueError`` naming the file for a missing file (for the checked-in one: how to make
    it), a file that is not a JSON object, a missing key or one that is not a number > 0,
    and, when ``control_dt`` is given, a file that records another ``control_dt``.

    >>> sorted(read_gains(None, 0.05))  # the checked-in training/configs/tuned_gains.json
    ['position_gain', 'velocity_gain']
    >>> read_gains(None, 0.03)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ValueError: no tuned gains for control_dt=0.03 (.../tuned_gains_dt0.03.json is missing); ...
    """
    dt = DEFAULT_CONTROL_DT if control_dt is None else control_dt
    if path is None:
        path = tuned_gains_path(dt)
        if not path.is_file():
            raise ValueError(
                f"no tuned gains for control_dt={dt:g} ({path} is missing); make them with "
                f"`python -m training.gain_search --control-dt {dt:g} --write-configs` or pass "
                "--gains FILE"
            )
        what = "tuned gains"
    else:
        what = "--gains"
    data = read_json_object(Path(path), what)
    gains = {}
    for key in GAIN_KEYS:
        if key not in data:
            raise ValueError(f"{what}: {path} has no {key!r}")
        gains[key] = finite_number(f"{what} {key} in {path}", data[key], 0, low_open=True)
    if control_dt is not None and "control_dt" in data:
        tuned = finite_number(f"{what} control_dt in {path}", data["control_dt"], 0, low_open=True)
        if abs(tuned - control_dt) > 1e-12 * max(1.0, control_dt):
            raise ValueError(
                f"{what}: {path} holds gains tuned for control_dt={tuned:g}, this run uses "
                f"control_dt={control_dt:g}"
            )
    return gains
