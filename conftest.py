"""Collection of the doctests (pyproject: --doctest-modules over the packages)."""

import importlib.util

# The old module paths of training/ (training/train_ppo.py, ...) are the new modules under their old
# names (each replaces itself in sys.modules): their doctests are collected at the new paths.
collect_ignore = [
    f"training/{name}.py"
    for name in ("train_ppo", "train_checks", "mappo", "residual", "train_rllib", "train_benchmarl",
                 "compare", "study", "gain_search", "gains", "statistics", "stop_signals")
]  # fmt: skip
# training/trainers/sb3/residual.py and cotransport_env/sb3.py subclass SB3 classes at import: without the train extra its module
# cannot be imported, so its doctests cannot run (the tests that need SB3 import it themselves).
if importlib.util.find_spec("stable_baselines3") is None:
    collect_ignore += ["training/trainers/sb3/residual.py", "cotransport_env/sb3.py"]
# cotransport_env/torchrl.py needs the torchrl extra.
if importlib.util.find_spec("torchrl") is None:
    collect_ignore.append("cotransport_env/torchrl.py")
# cotransport_env/benchmarl needs the benchmarl extra.
if importlib.util.find_spec("benchmarl") is None:
    collect_ignore.append("cotransport_env/benchmarl")
