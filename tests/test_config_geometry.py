"""TransportConfig validation and Theorem 1's checks on the contact directions."""

import numpy as np
import pytest

from cotransport_env import TransportConfig
from cotransport_env.geometry import check_contact_directions, default_contact_directions


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("n", [None, 5, 6, 7, 8, 12, 16])
def test_default_directions_satisfy_theorem(dim, n):
    n = n or dim + 1
    dirs = default_contact_directions(n, dim)
    assert dirs.shape == (n, dim)
    check_contact_directions(dirs)  # raises if not
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)


def test_paper_directions_for_three_robots():
    dirs = default_contact_directions(3, 2)
    th = 2 * np.pi * np.arange(3) / 3
    np.testing.assert_allclose(dirs, np.stack([np.cos(th), np.sin(th)], 1), atol=1e-15)


@pytest.mark.parametrize(
    ("dirs", "match"),
    [
        ([[1, 0], [0, 1], [-1, -1]], "unit norm"),
        ([[1, 0], [0, 1], [-1, 0]], "linearly independent"),  # l_0 and l_2 collinear
        ([[1, 0], [0.6, 0.8], [0, 1]], "positive spanning"),  # all in one half-plane
        ([[1.0], [1.0]], "linearly independent|positive spanning"),
        ([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, 0.8, 0]], "linearly independent"),
        (
            [[1, 0, 0], [0, 1, 0], [0, 0, 1], [np.sqrt(1 / 3)] * 3],
            "positive spanning",
        ),
        ([[1, 0], [0, 1]], "positive spanning"),  # too few vectors
    ],
)
def test_theorem_violations_are_named(dirs, match):
    dirs = np.array(dirs, float)
    norms = np.linalg.norm(dirs, axis=1, keepdims=True)
    if match != "unit norm":
        dirs = dirs / norms
    with pytest.raises(ValueError, match=match):
        check_contact_directions(dirs)


def test_positive_spanning_witness_is_reported():
    # Everything in the upper half-plane: l = [0, -1] sees no positive product.
    dirs = np.array([[1, 0], [0, 1], [-1, 0.001]], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    with pytest.raises(ValueError, match=r"l = \[") as err:
        check_contact_directions(dirs)
    assert "positive spanning" in str(err.value)


def test_positive_spanning_check_agrees_with_brute_force():
    rng = np.random.default_rng(7)
    grid = rng.normal(size=(20000, 3))
    grid /= np.linalg.norm(grid, axis=1, keepdims=True)
    agreed = 0
    for _ in range(60):
        dirs = rng.normal(size=(4, 3)) + np.array([0.8, 0, 0])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        brute_ok = (grid @ dirs.T).max(axis=1).min() > 0
        try:
            check_contact_directions(dirs)
            ours_ok = True
        except ValueError as e:
            assert "positive spanning" in str(e)
            ours_ok = False
        # a sampled sphere can miss a thin failing cap, never a passing one
        if ours_ok:
            assert brute_ok
        agreed += ours_ok == brute_ok
    assert agreed >= 57


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"dim": 4}, ValueError, "dim must be 1, 2 or 3"),
        ({"dim": 2.0}, TypeError, "dim must be an int"),
        ({"n_robots": 2}, ValueError, "n_robots must be >= dim"),
        ({"n_robots": 3, "dim": 3}, ValueError, "n_robots must be >= dim"),
        ({"robot_radius": 0.0}, ValueError, "robot_radius"),
        ({"object_radius": -1.0}, ValueError, "object_radius"),
        ({"contact_gain": float("nan")}, ValueError, "contact_gain"),
        ({"control_dt": 0.0}, ValueError, "control_dt"),
        ({"control_dt": 0.05, "physics_dt": 0.03}, ValueError, "physics_dt"),
        ({"control_dt": 0.05, "physics_dt": 0.1}, ValueError, "physics_dt"),
        ({"max_robot_speed": -2.0}, ValueError, "max_robot_speed"),
        ({"episode_seconds": 0.01}, ValueError, "episode_seconds"),
        ({"command": "spiral"}, ValueError, "known commands"),
        ({"command": 3}, TypeError, "command must be"),
        ({"start": "middle"}, ValueError, "start must be one of"),
        ({"start": "paper", "n_robots": 4}, ValueError, "start='paper'"),
        ({"max_separation": 0.85}, ValueError, "max_separation"),
        ({"start_velocity_noise": 20.0}, ValueError, "max_object_speed"),
        ({"action_penalty": -1.0}, ValueError, "action_penalty"),
        ({"lost_contact_seconds": 0.0}, ValueError, "lost_contact_seconds"),
        ({"contact_directions": [[1, 0], [0, 1]]}, ValueError, "shape"),
        ({"contact_directions": [[1, 0], [0, 1], [-1, 0]]}, ValueError, "linearly independent"),
        ({"contact_directions": [[1, 0], [0, 1], [0.6, 0.8]]}, ValueError, "positive spanning"),
        ({"contact_directions": [[2, 0], [0, 1], [-0.6, -0.8]]}, ValueError, "unit norm"),
    ],
)
def test_bad_config_values_raise_naming_the_field(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        TransportConfig(**kwargs)


def test_unknown_keyword_is_type_error_listing_valid_ones():
    with pytest.raises(TypeError, match="valid keywords"):
        TransportConfig.from_kwargs(n_robot=3)


def test_substeps_default_and_explicit():
    cfg = TransportConfig()
    assert cfg.n_substeps == 2 and cfg.substep_dt == pytest.approx(0.025)
    assert TransportConfig(control_dt=0.05, physics_dt=0.005).n_substeps == 10
    assert TransportConfig(control_dt=0.001).n_substeps == 1
    assert TransportConfig(control_dt=0.2).episode_steps == 100


def test_config_is_frozen_hashable_and_replace_revalidates():
    cfg = TransportConfig()
    with pytest.raises(AttributeError, match="cannot assign to field 'n_robots'"):
        cfg.n_robots = 4
    assert cfg == TransportConfig() and hash(cfg) == hash(TransportConfig())
    cfg4 = cfg.replace(n_robots=5, contact_directions=None)
    assert cfg4.n_robots == 5 and len(cfg4.contact_directions) == 5
    with pytest.raises(ValueError, match=r"control_dt must be a finite number > 0, got -1\.0"):
        cfg.replace(control_dt=-1.0)
