"""PPO training (:mod:`training.train_ppo`), the evaluation suite and the comparison of
policies on the cotransport envs; the QP baseline they compare with is :mod:`baselines`."""

from pathlib import Path

#: The package's input files: hyperparameters (``<mode>.json``) and the tuned QP gains
#: (``tuned_gains*.json``, :mod:`training.gains`).
CONFIG_DIR = Path(__file__).resolve().parent / "configs"
