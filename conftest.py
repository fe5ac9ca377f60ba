"""Collection of the doctests (pyproject: --doctest-modules over the packages)."""

import importlib.util

# training/residual.py and cotransport_env/sb3.py subclass SB3 classes at import: without the train extra its module
# cannot be imported, so its doctests cannot run (the tests that need SB3 import it themselves).
collect_ignore = (
    []
    if importlib.util.find_spec("stable_baselines3")
    else ["training/residual.py", "cotransport_env/sb3.py"]
)
# cotransport_env/torchrl.py needs the torchrl extra.
if importlib.util.find_spec("torchrl") is None:
    collect_ignore.append("cotransport_env/torchrl.py")
# cotransport_env/benchmarl needs the benchmarl extra.
if importlib.util.find_spec("benchmarl") is None:
    collect_ignore.append("cotransport_env/benchmarl")
