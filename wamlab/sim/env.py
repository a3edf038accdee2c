"""Gymnasium environment over a wamlab ``World`` (DESIGN.md, "Simulation", "Env").

``WamEnv`` wraps one ``wamlab.sim.world.World`` (one task, one embodiment) in the
Gymnasium API::

    env = make("move_pick", seed=0)              # or gymnasium.make("wamlab/<Task>-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observation (a ``spaces.Dict``):

* ``images``: ``{camera: uint8 [H, W, 3]}`` for the configured cameras (default head,
  wrist_left, wrist_right at 64x64); ``depth`` ``{camera: float32 [H, W]}`` (metres)
  and ``segmentation`` ``{camera: int32 [H, W]}`` (body id, -1 background) when the
  ``WorldConfig`` asks for them;
* ``state``: the robot's float32 proprioception vector (robot only: human episodes
  expose video + motion only, Being-M0.7 / FLOMO "human video");
* ``motion``: float32 [22], the unified head-root motion representation of the current
  frame (``wamlab.sim.motion``) in the episode's canonical frame. The canonical frame is
  fixed at ``reset`` from the first keypoints and each frame is encoded in O(1) from the
  previous one (``MotionTracker``); the sequence equals ``encode_motion`` over the whole
  episode history (tested);
* ``instruction``: the task's language instruction (``spaces.Text``).

Action: the robot's flat action (``G1Robot.action_layout``): ``"joint"`` mode 16 =
upper-body joint targets [11] (bounds: the joint ranges) | hand closure [2] ([0, 1]) |
locomotion (vx, vy, yaw_rate) [3] (bounds: ``G1Config.max_command``); ``"ee"`` mode 17 =
two EE deltas [6] each (bounds ``EE_DELTA_LIMITS`` per control step) | hands | locomotion.
Actions outside the bounds are clipped to them. An action of the wrong shape, that is not
real-valued numbers, or with a NaN/inf entry raises ``wamlab.errors.SimError`` (a
``ValueError``) naming the problem; the world is not stepped then. The human embodiment has an empty
action (``Box`` of shape (0,)); the body only moves with ``autopilot=True``, where the
task's scripted expert drives it (for a robot, ``autopilot=True`` likewise ignores the
given action, steps the expert's and reports it in ``info["action"]``).

Reward: sparse, 1.0 on the step at which the task first succeeds (then ``terminated``).
``truncated`` at ``max_steps`` (``WorldConfig.max_steps`` or the task's). ``info``:
``success``, ``progress`` (task progress TP in [0, 1]), ``subtask_index``,
``subtasks_done``, ``subtask_instruction``, ``privileged`` (object / EE poses of
``World.privileged``) and, after a divergence, ``error``.

Divergence: after every control step the env checks ``World.diverged()``, MuJoCo's
bad-qpos/qvel/qacc warnings (MuJoCo silently resets ``MjData`` when the acceleration
blows up) and the finiteness of every float observation. On any of them the episode
terminates with ``info["error"]`` naming the cause, and the observation is the last
finite one: a NaN never leaves the env. Stepping before ``reset`` or after a divergence
raises ``wamlab.errors.SimStateError`` (a ``RuntimeError``).

Observation layouts (``obs_layout=``): ``"wamlab"`` (the default, above) or
``"lerobot"``, a flat ``spaces.Dict`` with LeRobot's dataset / batch keys
(``wamlab.keys``), the layout LeRobot's policies read::

    observation.images.<camera>   uint8 [H, W, 3]
    observation.depth.<camera>    float32 [H, W] (when depth is on)
    observation.segmentation.<camera>  int32 [H, W] (when segmentation is on)
    observation.state             float32 [D] (robot only)
    observation.motion            float32 [22]
    task                          the instruction (``spaces.Text``)

``gymnasium.make("wamlab/PushToMark-v0", obs_layout="lerobot")`` passes it through.
:func:`lerobot_observation` converts one ``"wamlab"`` observation.

Registration: every task of the registry is registered as ``wamlab/<Task>-v0``
(``<Task>`` is the task name in CamelCase, e.g. ``move_pick`` -> ``wamlab/MovePick-v0``)
by :func:`register_envs`, which runs when this module is imported and is also declared
as wamlab's ``gymnasium.envs`` entry point in ``pyproject.toml`` (the plugin group that
gymnasium < 1.0 loads by itself). Gymnasium >= 1.0 loads no plugins, so in an
interpreter that has imported nothing of wamlab, name the module in the id, which
gymnasium imports first::

    gymnasium.make("wamlab.sim.env:wamlab/PushToMark-v0")

(after ``import wamlab.sim.env``, or :func:`load_gymnasium_entry_points`, the bare
``"wamlab/PushToMark-v0"`` works). ``env_id(task)`` gives the id.

Errors through ``gymnasium.make``: the ids are registered with ``order_enforce=False``,
because the env enforces the order itself: ``step`` before ``reset`` raises
:class:`wamlab.errors.SimStateError` (not gymnasium's ``ResetNeeded``). A ``reset``
option that is unknown, or a ``world_seed`` that is not an integer, raises
:class:`wamlab.errors.ConfigError`.
"""

from __future__ import annotations

import string
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from wamlab import keys
from wamlab.errors import ConfigError, SimError, SimStateError
from wamlab.sim.embodiment import EMBODIMENT_HUMAN, EMBODIMENT_ROBOT, Keypoints
from wamlab.sim.experts import make_expert
from wamlab.sim.motion import MotionSpec, _rot_z, _wrap, heading_yaw
from wamlab.sim.render import Renderer
from wamlab.sim.tasks import task_names
from wamlab.sim.world import World, WorldConfig

__all__ = [
    "EE_DELTA_LIMITS",
    "OBS_LAYOUTS",
    "MotionTracker",
    "WamEnv",
    "env_id",
    "lerobot_observation",
    "load_gymnasium_entry_points",
    "make",
    "register_envs",
]

# Bounds of one end-effector delta per control step: |dpos| (m) per axis, |drot| (rad).
EE_DELTA_LIMITS = (0.05, 0.25)
RENDER_SIZE = 256  # render() image size (head camera)
OBS_LAYOUT_WAMLAB = "wamlab"
OBS_LAYOUT_LEROBOT = "lerobot"
OBS_LAYOUTS = (OBS_LAYOUT_WAMLAB, OBS_LAYOUT_LEROBOT)
GYMNASIUM_ENTRY_POINT_GROUP = "gymnasium.envs"
INSTRUCTION_MAX_LEN = 512
_CHARSET = frozenset(string.printable)
# MuJoCo warnings that mean the simulation blew up (it resets MjData on bad qacc).
_DIVERGENCE_WARNINGS = {
    "bad qpos": mujoco.mjtWarning.mjWARN_BADQPOS,
    "bad qvel": mujoco.mjtWarning.mjWARN_BADQVEL,
    "bad qacc": mujoco.mjtWarning.mjWARN_BADQACC,
}


# ----------------------------------------------------------------------------- motion


class MotionTracker:
    """Incremental ``encode_motion``: one 22D frame per ``update``, O(1) each.

    ``start(kp)`` fixes the canonical frame from the first keypoints (origin at the head's
    ground projection, x along its heading) and returns frame 0; ``update(kp)`` returns the
    next frame from the previous head position and heading only. The frames equal
    ``encode_motion`` of the whole history (same formulas, same order of operations).
    """

    def __init__(self, floor_z: float = 0.0):
        self.floor_z = float(floor_z)
        self._Rc: np.ndarray | None = None

    def start(self, kp: Keypoints) -> np.ndarray:
        head_rot = np.asarray(kp.head_rot, np.float64)
        head_pos = np.asarray(kp.head_pos, np.float64)
        self.yaw0 = float(heading_yaw(head_rot))
        self.origin = np.array([head_pos[0], head_pos[1], self.floor_z])
        self._Rc = _rot_z(-self.yaw0)
        self._p_prev: np.ndarray | None = None
        self._psi_prev = 0.0
        self.frames = 0
        return self.update(kp)

    def update(self, kp: Keypoints) -> np.ndarray:
        if self._Rc is None:
            raise RuntimeError("MotionTracker.update: call start(keypoints) first")
        Rc = self._Rc
        p = (np.asarray(kp.head_pos, np.float64) - self.origin) @ Rc.T
        R = Rc @ np.asarray(kp.head_rot, np.float64)
        ee = np.concatenate([np.asarray(kp.hands, np.float64), np.asarray(kp.feet, np.float64)])
        ee = (ee - self.origin) @ Rc.T
        psi = float(heading_yaw(R))
        p_prev = p if self._p_prev is None else self._p_prev
        m = np.zeros(MotionSpec.DIM)
        dp = p - p_prev
        dp[2] = 0.0
        v = _rot_z(self._psi_prev).T @ dp
        m[MotionSpec.PLANAR_VEL] = v[:2]
        m[MotionSpec.HEIGHT] = p[2]
        m[MotionSpec.YAW_RATE] = _wrap(psi - self._psi_prev)
        H = _rot_z(psi)
        R_rel = H.T @ R
        m[MotionSpec.ROT6D] = np.concatenate([R_rel[:, 0], R_rel[:, 1]])
        m[MotionSpec.LOCAL_EE] = ((ee - p) @ H).reshape(12)
        self._p_prev, self._psi_prev = p, psi
        self.frames += 1
        return m


# ----------------------------------------------------------------------------- spaces


def _box_like(x: np.ndarray, low: float, high: float) -> spaces.Box:
    x = np.asarray(x)
    return spaces.Box(low=low, high=high, shape=x.shape, dtype=x.dtype)


def _per_camera_space(frames: dict[str, np.ndarray], low: float, high: float) -> spaces.Dict:
    return spaces.Dict({cam: _box_like(a, low, high) for cam, a in frames.items()})


_LEROBOT_CAMERA_GROUPS = {
    "images": keys.OBS_IMAGES,
    "depth": keys.OBS_DEPTH,
    "segmentation": "observation.segmentation",
}
_LEROBOT_VECTORS = {"state": keys.OBS_STATE, "motion": keys.OBS_MOTION, "instruction": keys.TASK}


def lerobot_observation(obs: dict[str, Any]) -> dict[str, Any]:
    """One ``"wamlab"``-layout observation (or observation space's ``spaces``) in the
    ``"lerobot"`` layout: ``images[cam]`` -> ``observation.images.<cam>``, ``state`` ->
    ``observation.state``, ``motion`` -> ``observation.motion``, ``instruction`` -> ``task``
    (depth and segmentation likewise, per camera). The values are not copied."""
    out: dict[str, Any] = {}
    for group, prefix in _LEROBOT_CAMERA_GROUPS.items():
        for cam, value in (obs.get(group) or {}).items():
            out[f"{prefix}.{cam}"] = value
    for name, key in _LEROBOT_VECTORS.items():
        if name in obs:
            out[key] = obs[name]
    return out


def _robot_action_bounds(world) -> tuple[np.ndarray, np.ndarray]:
    robot = world.embodiment
    mode = world.config.action_mode
    layout = robot.action_layout(mode)
    n = robot.action_dims[mode]
    lo, hi = np.zeros(n), np.zeros(n)
    if mode == "joint":
        rng = np.asarray(robot.upper_range, np.float64)
        lo[layout["upper_body"]], hi[layout["upper_body"]] = rng[:, 0], rng[:, 1]
    else:
        dpos, drot = EE_DELTA_LIMITS
        lim = np.array([dpos] * 3 + [drot] * 3)
        for side in ("left", "right"):
            lo[layout[f"ee_{side}"]], hi[layout[f"ee_{side}"]] = -lim, lim
    lo[layout["hands"]], hi[layout["hands"]] = 0.0, 1.0
    cmd = np.asarray(robot.cfg.max_command, np.float64)
    lo[layout["locomotion"]], hi[layout["locomotion"]] = -cmd, cmd
    return lo.astype(np.float32), hi.astype(np.float32)


# ----------------------------------------------------------------------------- env


class WamEnv(gym.Env):
    """Gymnasium env over one ``World`` (see the module docstring).

    Args:
        task: task name of ``wamlab.sim.tasks`` (or pass ``config``).
        embodiment, action_mode, randomize, cameras, image_size, depth, segmentation,
            max_steps: fields of ``WorldConfig`` (``None`` keeps its default).
        config: a complete ``WorldConfig`` instead of the fields above.
        render_mode: ``None`` or ``"rgb_array"`` (head camera at ``render_size``).
        autopilot: step the task's scripted expert instead of the given action (required
            for the human embodiment to move).
        world: an existing ``World`` to wrap (tests, benchmarks); overrides the rest.
        obs_layout: ``"wamlab"`` (nested: ``images`` / ``state`` / ``motion`` /
            ``instruction``) or ``"lerobot"`` (flat, LeRobot's keys; module docstring).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str | None = None,
        *,
        embodiment: str | None = None,
        action_mode: str | None = None,
        randomize: Sequence[str] | None = None,
        cameras: Sequence[str] | None = None,
        image_size: int | None = None,
        depth: bool | None = None,
        segmentation: bool | None = None,
        max_steps: int | None = None,
        config=None,
        render_mode: str | None = None,
        render_size: int = RENDER_SIZE,
        autopilot: bool = False,
        world=None,
        obs_layout: str = OBS_LAYOUT_WAMLAB,
    ) -> None:
        if obs_layout not in OBS_LAYOUTS:
            raise ConfigError(f"obs_layout must be one of {list(OBS_LAYOUTS)}, got {obs_layout!r}")
        self.obs_layout = obs_layout
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if world is None:
            if config is None:
                if task is None:
                    raise ConfigError("WamEnv: pass a task name (or a WorldConfig as config=)")
                fields = {
                    "embodiment": embodiment,
                    "action_mode": action_mode,
                    "randomize": None if randomize is None else tuple(randomize),
                    "cameras": None if cameras is None else tuple(cameras),
                    "image_size": image_size,
                    "depth": depth,
                    "segmentation": segmentation,
                    "max_steps": max_steps,
                }
                config = WorldConfig(
                    task=task, **{k: v for k, v in fields.items() if v is not None}
                )
            world = World(config)
        self.world = world
        self.config = world.config
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.autopilot = bool(autopilot)
        self.embodiment_name = getattr(world.embodiment, "name", self.config.embodiment)
        self.is_human = self.embodiment_name == EMBODIMENT_HUMAN
        if self.embodiment_name not in (EMBODIMENT_ROBOT, EMBODIMENT_HUMAN):
            raise ConfigError(f"unknown embodiment {self.embodiment_name!r}")
        self.control_dt = float(world.control_dt)
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.control_dt))}
        task_max = getattr(world.task, "max_steps", None)
        self.max_steps = self.config.max_steps if self.config.max_steps is not None else task_max
        self._motion = MotionTracker()
        self._expert = None
        self._render_renderer = None
        self._warn_adr = [int(w) for w in _DIVERGENCE_WARNINGS.values()]

        # Spaces from one real observation (shapes and dtypes exactly as the world makes
        # them); a World is reset at construction, so no extra reset is needed here.
        raw = world.observation()
        self._obs_keys = [k for k in ("depth", "segmentation") if k in raw]
        obs_spaces: dict[str, spaces.Space] = {
            "images": _per_camera_space(raw["images"], 0, 255),
        }
        if "depth" in raw:
            obs_spaces["depth"] = _per_camera_space(raw["depth"], 0.0, np.inf)
        if "segmentation" in raw:
            # body ids; distractors rebuild the world with more bodies at reset
            top = (
                np.iinfo(np.int32).max
                if "distractors" in self.config.randomize
                else world.model.nbody - 1
            )
            obs_spaces["segmentation"] = _per_camera_space(raw["segmentation"], -1, top)
        if not self.is_human:
            obs_spaces["state"] = _box_like(np.asarray(raw["state"], np.float32), -np.inf, np.inf)
        obs_spaces["motion"] = spaces.Box(-np.inf, np.inf, (MotionSpec.DIM,), np.float32)
        obs_spaces["instruction"] = spaces.Text(
            max_length=INSTRUCTION_MAX_LEN, min_length=0, charset=string.printable
        )
        if obs_layout == OBS_LAYOUT_LEROBOT:
            obs_spaces = lerobot_observation(obs_spaces)
        self.observation_space = spaces.Dict(obs_spaces)
        if self.is_human:
            self.action_space = spaces.Box(0.0, 0.0, (0,), np.float32)
        else:
            lo, hi = _robot_action_bounds(world)
            if lo.shape[0] != world.action_dim:
                raise ConfigError(
                    f"action bounds have {lo.shape[0]} entries but the world's action_dim is {world.action_dim}"
                )
            self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        self._elapsed = 0
        self._done_error: str | None = None
        self._succeeded = False
        self._last_obs: dict[str, Any] | None = None
        self._needs_reset = True

    # ------------------------------------------------------------------ API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the world: ``World.reset(seed)`` when a seed is given (so ``env.reset(seed=s)``
        starts exactly like ``World.reset(seed=s)``), else with a seed drawn from the env's
        generator (seeded by the last given seed). ``info["world_seed"]`` is the seed used.

        ``options``: ``{"world_seed": int}`` overrides the world's seed.
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"world_seed"}
        if unknown:
            raise ConfigError(f"reset: unknown options {sorted(unknown)}; known: ['world_seed']")
        world_seed = options.get("world_seed")
        if world_seed is not None and (isinstance(world_seed, bool)
                                       or not isinstance(world_seed, int | np.integer)):
            raise ConfigError(f"reset: options['world_seed'] must be an integer, got {world_seed!r}")
        if world_seed is None:
            world_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.world.reset(seed=int(world_seed))
        self._world_seed = int(world_seed)
        self._elapsed = 0
        self._done_error = None
        self._succeeded = False
        self._needs_reset = False
        self._warn_counts = self._warnings()
        if self.autopilot:  # a fresh expert: the world may have been rebuilt (distractors)
            self._expert = make_expert(self.world)
            self._expert.reset(self.world)
        raw = self.world.observation()
        self._motion = MotionTracker()
        obs = self._make_obs(raw, start=True)
        error = self._check_obs(obs)
        if error is not None:
            raise SimStateError(f"reset produced an invalid observation: {error}")
        obs = self._present(obs)
        self._last_obs = obs
        info = self._info()
        info["world_seed"] = self._world_seed
        return obs, info

    def step(self, action):
        if self._needs_reset:
            raise SimStateError("step() before reset(): call reset() first")
        if self._done_error is not None:
            raise SimStateError(
                f"the simulation diverged ({self._done_error}); call reset() before stepping again"
            )
        applied = self._apply(action)
        self._elapsed += 1
        error = self._divergence()
        obs = None
        if error is None:
            obs = self._make_obs(self.world.observation())
            error = self._check_obs(obs)
        if error is not None:
            self._done_error = error
            info = {"error": error, "success": False, "progress": 0.0}
            # the last finite observation, as fresh arrays (never a NaN observation)
            return _copy_obs(self._last_obs), 0.0, True, False, info
        obs = self._present(obs)
        self._last_obs = obs
        success = bool(self.world.success())
        reward = 1.0 if success and not self._succeeded else 0.0
        self._succeeded = self._succeeded or success
        terminated = success
        truncated = (
            (not terminated) and self.max_steps is not None and self._elapsed >= self.max_steps
        )
        info = self._info(success)
        if applied is not None:
            info["action"] = applied
        return obs, reward, terminated, bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if (
            self._render_renderer is not None
            and self._render_renderer.model is not self.world.model
        ):
            self._render_renderer.close()  # the world was rebuilt (distractors axis)
            self._render_renderer = None
        if self._render_renderer is None:
            cam = self.world.embodiment.cameras["head"]
            self._render_renderer = Renderer(
                self.world.model, {"head": cam}, width=self.render_size, height=self.render_size
            )
        return self._render_renderer.render(self.world.data, "head").rgb

    def close(self) -> None:
        if self._render_renderer is not None:
            self._render_renderer.close()
            self._render_renderer = None
        close = getattr(self.world, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------------------ helpers

    @property
    def elapsed_steps(self) -> int:
        return self._elapsed

    @property
    def expert(self):
        """The scripted expert driving the body when ``autopilot`` (None before the first reset)."""
        return self._expert

    def validate_action(self, action) -> np.ndarray:
        """The action as float64 of the right shape, clipped to the bounds.

        Raises :class:`wamlab.errors.SimError` (a ``ValueError``) naming the problem for
        an action that is not a real-valued array (None, strings, ragged lists, complex),
        has the wrong shape, or holds NaN / inf. Finite out-of-range values are clipped
        (documented behaviour, as in ``gymnasium.wrappers.ClipAction``).
        """
        try:
            a = np.asarray(action)
        except Exception as exc:  # ragged nested lists, tensors that need grad, ...
            raise SimError(f"action must be a numeric array of shape {self.action_space.shape}, "
                           f"got {type(action).__name__} ({exc})") from None
        if a.dtype == object or not (np.issubdtype(a.dtype, np.integer)
                                     or np.issubdtype(a.dtype, np.floating) or a.dtype == bool):
            raise SimError(f"action must be a real-valued numeric array, got dtype {a.dtype}")
        a = a.astype(np.float64)
        shape = self.action_space.shape
        if a.shape != shape:
            if a.size == 0 and shape == (0,):
                a = a.reshape(0)
            else:
                raise SimError(
                    f"action must have shape {shape} ({self.config.action_mode} mode, "
                    f"{self.embodiment_name}), got shape {a.shape}"
                )
        bad = ~np.isfinite(a)
        if bad.any():
            raise SimError(
                f"action has non-finite entries (NaN/inf) at indices {np.flatnonzero(bad).tolist()}"
            )
        return np.clip(a, self.action_space.low, self.action_space.high)

    def _apply(self, action) -> np.ndarray | None:
        # validated even when the autopilot ignores it (None is accepted then)
        a = None if (self.autopilot and action is None) else self.validate_action(action)
        if self.autopilot:
            if self.is_human:
                cmd = self._expert.act_human(self.world)
                if isinstance(cmd, dict):
                    self.world.apply_human(**cmd)
                else:
                    self.world.apply_human(*cmd)
                return None
            expert_action = np.asarray(self._expert.act(self.world), np.float64)
            self.world.apply_action(expert_action)
            return expert_action.astype(np.float32)
        if self.is_human:
            self.world.apply_human(None, np.zeros(2), np.zeros(3))  # stand still, hands open
            return None
        self.world.apply_action(a)
        return None

    def _warnings(self) -> list[int]:
        w = self.world.data.warning
        return [int(w[i].number) for i in self._warn_adr]

    def _divergence(self) -> str | None:
        reason = self.world.diverged()
        if reason:
            return str(reason)
        counts = self._warnings()
        for (name, _), old, new in zip(_DIVERGENCE_WARNINGS.items(), self._warn_counts, counts):
            if new > old:
                self._warn_counts = counts
                return f"simulation diverged: MuJoCo warning '{name}' at t = {self.world.data.time:.3f} s"
        return None

    def _make_obs(self, raw: dict[str, Any], start: bool = False) -> dict[str, Any]:
        kp = raw["keypoints"]
        m = self._motion.start(kp) if start else self._motion.update(kp)
        obs: dict[str, Any] = {"images": dict(raw["images"])}
        for k in self._obs_keys:
            obs[k] = dict(raw[k])
        if not self.is_human:
            obs["state"] = np.asarray(raw["state"], np.float32)
        obs["motion"] = m.astype(np.float32)
        obs["instruction"] = self.world.instruction
        return obs

    def _present(self, obs: dict[str, Any]) -> dict[str, Any]:
        """A checked observation in the env's ``obs_layout``."""
        return lerobot_observation(obs) if self.obs_layout == OBS_LAYOUT_LEROBOT else obs

    @staticmethod
    def _check_obs(obs: dict[str, Any]) -> str | None:
        for key in ("state", "motion"):
            if key in obs and not np.isfinite(obs[key]).all():
                return f"simulation diverged: non-finite observation '{key}'"
        if "depth" in obs:
            for cam, d in obs["depth"].items():
                if not np.isfinite(d).all():
                    return f"simulation diverged: non-finite depth of camera '{cam}'"
        return None

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        w = self.world
        idx = int(w.subtask_index())
        subs = list(w.subtask_instructions)
        return {
            "success": bool(w.success()) if success is None else success,
            "progress": float(w.progress()),
            "subtask_index": idx,
            "subtasks_done": [bool(x) for x in w.subtasks_done()],
            "subtask_instruction": subs[min(idx, len(subs) - 1)] if subs else "",
            "privileged": w.privileged(),
        }


def _copy_obs(obs: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obs.items():
        if isinstance(v, dict):
            out[k] = {c: np.array(a, copy=True) for c, a in v.items()}
        elif isinstance(v, np.ndarray):
            out[k] = v.copy()
        else:
            out[k] = v
    return out


# ----------------------------------------------------------------------------- registry


def env_id(task: str) -> str:
    """Gymnasium id of a task: ``wamlab/<CamelCase task>-v0``."""
    if "_" in task or task.islower():
        name = "".join(part[:1].upper() + part[1:] for part in task.replace("-", "_").split("_"))
    else:
        name = task
    return f"wamlab/{name}-v0"


def register_envs() -> list[str]:
    """Register ``wamlab/<Task>-v0`` for every task of the registry (idempotent); returns the ids.

    Also wamlab's ``gymnasium.envs`` entry point. Registered with ``order_enforce=False``:
    the env raises :class:`~wamlab.errors.SimStateError` on a step before reset itself.
    """
    ids = []
    for name in task_names():
        eid = env_id(name)
        if eid not in gym.registry:
            gym.register(id=eid, entry_point="wamlab.sim.env:WamEnv", kwargs={"task": name},
                         order_enforce=False)
        ids.append(eid)
    return ids


def load_gymnasium_entry_points(group: str = GYMNASIUM_ENTRY_POINT_GROUP) -> list[str]:
    """Call every installed ``gymnasium.envs`` entry point (wamlab's and other packages'),
    as gymnasium < 1.0 did at import; returns the names of those that loaded.

    An entry point that names a module is imported; one that names a function is called.
    """
    loaded = []
    for ep in entry_points(group=group):
        target = ep.load()
        if callable(target):
            target()
        loaded.append(ep.name)
    return loaded


def make(task: str, **kwargs) -> WamEnv:
    """``WamEnv(task, **kwargs)``: the unwrapped env (``gymnasium.make(env_id(task))`` adds wrappers)."""
    return WamEnv(task, **kwargs)


try:  # register on import; the task registry is another module, absent in partial checkouts
    register_envs()
except ImportError:  # pragma: no cover
    pass
