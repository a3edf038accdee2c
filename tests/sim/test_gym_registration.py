"""Gymnasium integration: the ``gymnasium.envs`` entry point, ids without a wamlab import,
the LeRobot observation layout and wamlab's errors through ``gymnasium.make``."""

import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from wamlab import keys
from wamlab.errors import ConfigError, SimStateError
from wamlab.sim import env as wenv

REPO = Path(__file__).resolve().parents[2]
TASK_ID = "wamlab/PushToMark-v0"


def _fresh_python(code: str, tmp_path: Path) -> str:
    """Run ``code`` in a new interpreter outside the repository (nothing of wamlab imported)."""
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_pyproject_declares_the_gymnasium_entry_point():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["entry-points"]["gymnasium.envs"] == {"wamlab": "wamlab.sim.env:register_envs"}


def test_gym_make_in_a_fresh_interpreter_through_the_entry_point(tmp_path):
    out = _fresh_python(f"""
import sys
from importlib.metadata import entry_points
import gymnasium as gym
assert not [m for m in sys.modules if m.split('.')[0] == 'wamlab'], 'wamlab imported too early'
for ep in entry_points(group='gymnasium.envs'):
    if ep.name == 'wamlab':
        ep.load()()
env = gym.make({TASK_ID!r}, max_steps=3)
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
print(type(env.unwrapped).__name__, sorted(obs)[:2])
env.close()
""", tmp_path)
    assert "WamEnv" in out


def test_gym_make_with_the_module_prefixed_id_in_a_fresh_interpreter(tmp_path):
    out = _fresh_python(f"""
import sys
import gymnasium as gym
assert not [m for m in sys.modules if m.split('.')[0] == 'wamlab']
env = gym.make('wamlab.sim.env:{TASK_ID}', obs_layout='lerobot')
obs, info = env.reset(seed=1)
print(sorted(obs))
env.close()
""", tmp_path)
    assert "observation.state" in out and "observation.images.head" in out


@pytest.fixture(scope="module")
def lerobot_env():
    e = gym.make(TASK_ID, obs_layout="lerobot")
    yield e
    e.close()


def test_lerobot_layout_keys_and_check_env(lerobot_env):
    space = lerobot_env.observation_space
    expected = {keys.image_key(c) for c in keys.CAMERAS} | {keys.OBS_STATE, keys.OBS_MOTION, keys.TASK}
    assert set(space.spaces) == expected
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unbounded Box / non-normalised action notes
        check_env(lerobot_env.unwrapped, skip_render_check=True)
    obs, _ = lerobot_env.reset(seed=0)
    assert obs in space
    assert obs[keys.image_key("head")].dtype == np.uint8 and obs[keys.OBS_MOTION].shape == (22,)
    obs, *_ = lerobot_env.step(lerobot_env.action_space.sample())
    assert set(obs) == expected and obs in space


def test_lerobot_observation_maps_the_nested_layout():
    img, depth = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32)
    nested = {"images": {"head": img}, "depth": {"head": depth}, "state": np.zeros(3),
              "motion": np.zeros(22), "instruction": "push"}
    flat = wenv.lerobot_observation(nested)
    assert flat[keys.image_key("head")] is img and flat[keys.depth_key("head")] is depth
    assert flat[keys.TASK] == "push" and set(flat) == {keys.image_key("head"), keys.depth_key("head"),
                                                        keys.OBS_STATE, keys.OBS_MOTION, keys.TASK}


def test_wamlab_errors_through_gym_make(lerobot_env):
    fresh = gym.make(TASK_ID)
    try:
        with pytest.raises(SimStateError, match="before reset"):
            fresh.step(fresh.action_space.sample())
    finally:
        fresh.close()
    with pytest.raises(ConfigError, match="world_seed"):
        lerobot_env.reset(options={"world_seed": "x"})
    with pytest.raises(ConfigError, match="world_seed"):
        lerobot_env.reset(options={"world_seed": True})
    with pytest.raises(ConfigError, match="obs_layout"):
        gym.make(TASK_ID, obs_layout="pusht")
