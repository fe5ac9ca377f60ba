"""Rendering: frames, the world-to-pixel map, human mode headless, the env hooks, the script."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # before pygame initialises a display

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import DependencyNotInstalled

from cotransport_env import CoTransportEnv, TransportConfig
from cotransport_env.rendering import (
    DEFAULT_SIZE,
    ROBOT_COLORS,
    Renderer,
    Trail,
    ViewTransform,
    render_frame,
    tile_frames,
)

ENV_ID = "cotransport_env:CoTransport-v1"
CFG2 = TransportConfig()


def frame_for(env, **kw):
    sim = env.unwrapped.sim
    return render_frame(
        sim.robot_pos[0],
        sim.object_pos[0],
        sim.object_vel[0],
        sim.command_vel[0],
        config=env.unwrapped.config,
        time=float(sim.time[0]),
        **kw,
    )


def test_package_import_does_not_import_pygame():
    code = "import sys, cotransport_env; sys.exit('pygame' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.parametrize(
    "kwargs", [{"dim": 1, "n_robots": 2}, {}, {"dim": 3, "n_robots": 4}, {"dim": 3, "n_robots": 6}]
)
def test_env_rgb_array_frames_in_every_dim(kwargs):
    env = gym.make(ENV_ID, render_mode="rgb_array", **kwargs)
    obs, _ = env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8
    assert first.shape == (DEFAULT_SIZE[1], DEFAULT_SIZE[0], 3)
    for _ in range(10):
        env.step(env.action_space.sample())
    second = env.render()
    assert second.shape == first.shape
    # The state moved (time text, robots), so the picture must too.
    assert (first != second).any(axis=-1).sum() > 100
    env.close()


def test_frame_size_is_width_by_height():
    img = render_frame(
        CFG2.direction_matrix * CFG2.contact_radius,
        np.zeros(2),
        np.zeros(2),
        np.zeros(2),
        config=CFG2,
        size=(320, 200),
    )
    assert img.shape == (200, 320, 3) and img.dtype == np.uint8


def test_robot_drawn_where_the_state_says():
    robots = CFG2.direction_matrix * CFG2.contact_radius
    robots[0] = [1.7, -1.1]  # away from the object, the arrows and the other robots
    obj, v_o, v_c = np.array([0.3, 0.2]), np.array([0.0, 0.6]), np.array([-0.5, 0.4])
    view = ViewTransform.following(obj)
    img = render_frame(robots, obj, v_o, v_c, config=CFG2)
    col, row = np.round(view.to_pixel(robots[0])).astype(int)
    assert tuple(img[row, col]) == ROBOT_COLORS[0]
    # The robot is a disc of radius D: its colour stops about D * scale from the centre.
    r = CFG2.robot_radius * view.scale
    assert tuple(img[row, col + round(r) - 3]) == ROBOT_COLORS[0]
    assert tuple(img[row, col + round(r) + 3]) != ROBOT_COLORS[0]
    # Moving the robot moves its disc.
    robots[0] = [1.7, 1.1]
    moved = render_frame(robots, obj, v_o, v_c, config=CFG2)
    assert tuple(moved[row, col]) != ROBOT_COLORS[0]
    col2, row2 = np.round(view.to_pixel(robots[0])).astype(int)
    assert tuple(moved[row2, col2]) == ROBOT_COLORS[0]


def test_view_transform_follows_the_object_and_flips_y():
    view = ViewTransform.following(np.array([5.0, -2.0]), size=(700, 500), view_width=7.0)
    assert view.scale == pytest.approx(100.0)
    np.testing.assert_allclose(view.to_pixel(np.array([5.0, -2.0])), [350, 250])
    np.testing.assert_allclose(view.to_pixel(np.array([6.0, -1.0])), [450, 150])
    # 1D lies on y = 0, 3D drops z.
    np.testing.assert_allclose(ViewTransform.following([2.0]).to_pixel([3.0])[1], 300)
    v3 = ViewTransform.following([0.0, 0.0, 5.0])
    np.testing.assert_allclose(v3.to_pixel([1.0, 0.0, -3.0]), v3.to_pixel([1.0, 0.0, 9.0]))


def test_env_render_matches_render_frame_of_its_state():
    env = CoTransportEnv(render_mode="rgb_array")
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample())
    trail = env.renderer.trail.as_array(2)
    np.testing.assert_array_equal(env.render(), frame_for(env, trail=trail))


def test_trail_records_and_resets_on_env_reset():
    env = CoTransportEnv(render_mode="rgb_array", command="constant")
    env.reset(seed=0)
    assert len(env.renderer.trail) == 1
    for _ in range(30):
        env.step(np.zeros(env.action_space.shape))
    assert len(env.renderer.trail) == 31  # control_dt 0.05 s: every step is a trail sample
    np.testing.assert_allclose(env.renderer.trail.as_array(2)[-1], env.unwrapped.sim.object_pos[0])
    env.reset(seed=1)
    assert len(env.renderer.trail) == 1
    np.testing.assert_allclose(env.renderer.trail.as_array(2)[0], env.unwrapped.sim.object_pos[0])


def test_trail_is_bounded_and_subsampled():
    trail = Trail(maxlen=4, stride=3)
    trail.reset([0.0])
    for k in range(1, 31):
        trail.record([float(k)])
    np.testing.assert_array_equal(trail.as_array(1)[:, 0], [21, 24, 27, 30])
    # At a 1 ms control period the renderer samples every 50th step, not every step.
    assert Renderer(TransportConfig(control_dt=0.001)).trail.stride == 50


def test_trail_changes_the_picture():
    args = (CFG2.direction_matrix * CFG2.contact_radius, np.zeros(2), np.zeros(2), np.zeros(2))
    without = render_frame(*args, config=CFG2)
    path = np.stack([np.linspace(-2.5, 0, 20), np.full(20, 1.5)], axis=1)
    with_trail = render_frame(*args, config=CFG2, trail=path)
    view = ViewTransform.following(np.zeros(2))
    col, row = np.round(view.to_pixel(path[10])).astype(int)
    assert (with_trail[row - 1 : row + 2, col] != without[row - 1 : row + 2, col]).any()


def test_human_mode_headless_does_not_crash():
    env = gym.make(ENV_ID, render_mode="human", dim=3, n_robots=4, control_dt=0.01)
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    assert env.render() is None
    env.close()
    env.close()  # closing twice is allowed
    env.reset(seed=1)  # and a later frame reopens the window
    env.close()


def test_missing_pygame_raises_dependency_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # makes `import pygame` fail
    with pytest.raises(DependencyNotInstalled, match=r'pip install "cotransport-env\[render\]"'):
        CoTransportEnv(render_mode="rgb_array")
    with pytest.raises(DependencyNotInstalled, match="pygame"):
        render_frame(np.zeros((3, 2)), np.zeros(2), np.zeros(2), np.zeros(2), config=CFG2)
    CoTransportEnv().reset(seed=0)  # without a render mode pygame is never needed


def test_bad_inputs_raise_clear_errors():
    good = (np.zeros((3, 2)), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match=r"robot_pos must have shape \(3, 2\)"):
        render_frame(np.zeros((3, 3)), *good[1:], config=CFG2)
    with pytest.raises(ValueError, match=r"trail must have shape \(T, 2\)"):
        render_frame(*good, config=CFG2, trail=np.zeros(5))
    with pytest.raises(TypeError, match="config must be a TransportConfig"):
        render_frame(*good, config={"dim": 2})
    with pytest.raises(ValueError, match="size width"):
        render_frame(*good, config=CFG2, size=(0, 100))
    with pytest.raises(ValueError, match="view_width"):
        render_frame(*good, config=CFG2, view_width=-1.0)
    with pytest.raises(ValueError, match="render_mode must be one of"):
        CoTransportEnv(render_mode="ansi")
    with pytest.raises(ValueError, match="frame 1 has shape"):
        tile_frames([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)])


def test_diverged_state_still_draws():
    frame = render_frame(
        np.full((3, 2), np.nan), np.array([np.inf, 0.0]), np.full(2, 1e9), np.zeros(2), config=CFG2
    )
    assert frame.shape == (600, 600, 3)


def test_tile_frames_grid():
    frames = [np.full((4, 6, 3), k, np.uint8) for k in range(5)]
    grid = tile_frames(frames, ncols=3, gap=1)
    assert grid.shape == (2 * 4 + 1, 3 * 6 + 2, 3)
    assert (grid[:4, :6] == 0).all() and (grid[:4, 7:13] == 1).all()
    assert (grid[5:, 7:13] == 4).all()
    assert (grid[5:, 14:] == 60).all()  # the empty sixth cell


def test_gymnasium_check_env_with_rgb_array_without_warnings():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, render_mode="rgb_array")
    assert env.metadata["render_fps"] == 20
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_render_without_mode_warns_and_returns_none():
    env = CoTransportEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    assert env.renderer is None


def test_gymnasium_render_wrappers():
    # RecordVideo needs moviepy (not installed here); RenderCollection is the same frame path.
    env = gym.wrappers.RenderCollection(gym.make(ENV_ID, render_mode="rgb_array"))
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    frames = env.render()
    assert len(frames) == 4 and all(f.shape == (600, 600, 3) for f in frames)


@pytest.mark.parametrize("policy", ["qp", "zero"])
def test_render_script_writes_a_gif(tmp_path, policy):
    from PIL import Image

    from training.render import main

    out = tmp_path / f"{policy}.gif"
    summary = main(["--policy", policy, "--out", str(out), "--steps", "4", "--seed", "1"])
    assert out.stat().st_size > 0
    with Image.open(out) as im:
        assert im.n_frames == 5 == summary["frames"]  # the reset frame and one per step
        assert im.size == DEFAULT_SIZE


def test_render_script_env_options_and_subsampling(tmp_path):
    from training.render import main

    out = tmp_path / "paper.gif"
    args = ["--out", str(out), "--steps", "20", "--command", "paper", "--start", "paper"]
    summary = main([*args, "--control-dt", "0.01", "--fps", "25"])
    # 100 Hz control, 25 fps video: every 4th step is a frame, plus the reset frame.
    assert summary["fps"] == 25 and summary["frames"] == 6


def test_render_script_rejects_bad_policy_and_suffix(tmp_path):
    from training.render import main

    with pytest.raises(ValueError, match="--policy must be one of"):
        main(["--policy", str(tmp_path / "nope.zip"), "--out", str(tmp_path / "a.gif")])
    with pytest.raises(ValueError, match="--out must end in one of"):
        main(["--out", str(tmp_path / "a.avi")])


def test_render_script_refuses_a_bare_sb3_model(tmp_path):
    # A stable-baselines3 zip is code (cloudpickle): the script plays run folders only
    # (tests/test_safe_loading.py renders one).
    from stable_baselines3 import PPO

    from training.render import main

    model = PPO("MlpPolicy", CoTransportEnv(), n_steps=64, batch_size=64, device="cpu", seed=0)
    model.save(tmp_path / "ppo")  # writes ppo.zip; both spellings are refused
    for policy in (tmp_path / "ppo.zip", tmp_path / "ppo"):
        with pytest.raises(ValueError, match=r"is code.*training\.convert_run"):
            main(["--policy", str(policy), "--out", str(tmp_path / "p.gif"), "--steps", "2"])
    assert not (tmp_path / "p.gif").exists()


def test_render_script_mp4_without_writer_suggests_gif(tmp_path, monkeypatch):
    from training.render import main

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if it were not installed
    with pytest.raises(DependencyNotInstalled, match=r"--out rollout\.gif"):
        main(["--out", str(tmp_path / "a.mp4"), "--steps", "1"])
    assert not (tmp_path / "a.mp4").exists()


def test_rendering_env_pickles_and_keeps_its_trail():
    import pickle

    env = CoTransportEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    copy = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(copy.render(), env.render())
    assert len(copy.renderer.trail) == 2


# ---------------------------------------------------------------- vector and PettingZoo envs
def test_vector_env_renders_one_sub_env_or_a_tiled_grid():
    from cotransport_env.vector_env import CoTransportVectorEnv

    one = CoTransportVectorEnv(num_envs=4, render_mode="rgb_array", render_indices=2)
    grid = CoTransportVectorEnv(num_envs=4, render_mode="rgb_array", render_indices=[0, 1, 2, 3])
    single = CoTransportEnv(render_mode="rgb_array")
    one.reset(seed=10)
    grid.reset(seed=10)
    single.reset(seed=12)
    for _ in range(5):
        a = np.full((4, 6), 0.2, np.float32)
        one.step(a)
        grid.step(a)
        single.step(a[2])
    frame = one.render()
    np.testing.assert_array_equal(frame, single.render())  # sub-env 2 == seed 10 + 2
    tiles = grid.render()
    assert tiles.dtype == np.uint8 and tiles.shape[0] > frame.shape[0]
    assert tiles.shape[1] > frame.shape[1]
    with pytest.raises(ValueError, match="render_indices"):
        CoTransportVectorEnv(num_envs=2, render_mode="rgb_array", render_indices=[5])
    human = CoTransportVectorEnv(num_envs=2, render_mode="human", render_indices=[0, 1])
    human.reset(seed=0)
    human.step(np.zeros((2, 6)))
    assert human.render() is None
    human.close()


def test_pettingzoo_render_test_and_frames_match_the_team_env():
    from pettingzoo.test import render_test

    from cotransport_env import env as aec_env
    from cotransport_env import parallel_env

    render_test(lambda render_mode=None: aec_env(render_mode=render_mode))  # it needs AEC
    pz = parallel_env(render_mode="rgb_array")
    pz.reset(seed=3)
    team = CoTransportEnv(render_mode="rgb_array")
    team.reset(seed=3)
    np.testing.assert_array_equal(pz.render(), team.render())


def test_gymnasium_record_video_writes_an_mp4(tmp_path):
    from gymnasium.wrappers import RecordVideo

    import cotransport_env  # noqa: F401

    env = RecordVideo(
        gym.make("CoTransport-v1", render_mode="rgb_array", episode_seconds=1.0),
        str(tmp_path / "videos"),  # a fresh folder: RecordVideo warns when it exists
        episode_trigger=lambda episode: True,
        disable_logger=True,
    )
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(np.zeros(6, np.float32))
        done = term or trunc
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
