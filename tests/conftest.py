import os

# Rendering tests and check_env's render checks run headless.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(params=["numba", "numpy"])
def both_backends(request):
    """The test on both backends (a module opts in with ``pytestmark =
    pytest.mark.usefixtures("both_backends")``): the env-level numbers hold the numpy rules to
    independent values too, not only through the kernel comparison (where a wrong rule in both
    would agree)."""
    from cotransport_env import compiled

    if request.param == "numba" and not compiled.AVAILABLE:
        pytest.skip("numba is not installed")
    previous = compiled.set_default_backend(request.param)
    yield request.param
    compiled.set_default_backend(previous)
