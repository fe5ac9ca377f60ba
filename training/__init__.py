"""Training, evaluation and comparison on the cotransport envs; the QP baseline they compare
with is :mod:`baselines`. The rooms:

- :mod:`training.runs`: the run-folder format (record, data-only policy files, atomic writes,
  ``--overwrite``'s rule, training-time evaluations, stop signals), one for every trainer;
- :mod:`training.trainers`: the trainers as adapters (SB3's modes in
  :mod:`~training.trainers.sb3`, :mod:`~training.trainers.rllib`,
  :mod:`~training.trainers.benchmarl`), each writing through :mod:`training.runs`;
- :mod:`training.evaluation`: seeded evaluation, statistics, the tuned gains, the comparison
  and the study;
- :mod:`training.policies` (``load_run``: a run folder as a policy), :mod:`training.render`,
  :mod:`training.demo`, :mod:`training.convert_run`, :mod:`training.cli`.

The modules ``training.train_ppo``, ``training.compare``, ``training.study`` (and the other
names of earlier versions) are the same modules under their old paths: imports and
``python -m training.<name>`` commands keep working.
"""

from pathlib import Path

#: The package's input files: hyperparameters (``<mode>.json``) and the tuned QP gains
#: (``tuned_gains*.json``, :mod:`training.evaluation.gains`).
CONFIG_DIR = Path(__file__).resolve().parent / "configs"
#: The shipped runs (``<preset>/<group>/seed<k>``, data files only).
MODELS_DIR = Path(__file__).resolve().parent / "models"
