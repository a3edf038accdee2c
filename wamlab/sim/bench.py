"""``wamlab bench sim``: physics, rendering and env throughput, and the env's overhead.

All numbers come from one run on one model (the task's compiled world, robot, three
64x64 cameras):

* ``physics_steps_per_s``: bare ``mj_step`` on a copy of the world's ``MjData``;
* ``render_frames_per_s``: RGB frames/s of the three cameras through ``mujoco.Renderer``
  (``render_wamlab_frames_per_s``: through ``wamlab.sim.render.Renderer``);
* ``env_steps_per_s``: ``WamEnv.step`` with observations (images, state, motion, info);
* ``bare_loop_steps_per_s``: the same work per control step written as a plain MuJoCo
  loop: set ``ctrl``, ``control_dt / timestep`` ``mj_step`` calls, three renders;
* ``env_overhead_x`` = env step time / bare-loop step time: how many times longer an env
  step takes than the bare loop (target <= 1.3x).

The breakdown ``*_ms`` splits an env step into the world's parts (``apply_action``:
action -> controller -> substeps; ``observation``: renders + state + keypoints; the info
calls) and the env's own remainder (validation, motion, divergence and finiteness
checks), so excess overhead can be attributed to the code that causes it.
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np

from wamlab.bench import suite
from wamlab.sim.env import WamEnv

BENCH_TASK = "MovePick"


def _rate(fn, n: int, warmup: int = 2) -> float:
    """Mean seconds per call of ``fn`` over ``n`` calls after ``warmup``."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def _walk_action(env) -> np.ndarray:
    """A valid, moving action: mid-range arm targets, hands open, slow forward walk."""
    a = (env.action_space.low + env.action_space.high) / 2
    lay = env.world.embodiment.action_layout(env.config.action_mode)
    a[lay["hands"]] = 0.0
    a[lay["locomotion"]] = [0.2, 0.0, 0.1]
    return a.astype(np.float32)


@suite("sim")
def bench_sim(quick: bool) -> dict[str, Any]:
    """Physics steps/s, rendered frames/s, env steps/s and the env's overhead over a bare loop."""
    n_phys = 500 if quick else 3000
    n_render = 20 if quick else 100
    n_env = 20 if quick else 100
    out: dict[str, Any] = {"task": BENCH_TASK}

    env = WamEnv(BENCH_TASK)
    world = env.world
    model = world.model
    cams = list(world.config.cameras)
    size = int(world.config.image_size)
    substeps = int(round(world.control_dt / model.opt.timestep))
    out.update(
        control_dt_s=world.control_dt,
        timestep_s=model.opt.timestep,
        substeps=substeps,
        cameras=",".join(cams),
        image_size=size,
        nbody=model.nbody,
        ngeom=model.ngeom,
    )
    env.reset(seed=0)
    action = _walk_action(env)
    for _ in range(3):
        env.step(action)

    # -- bare MuJoCo: physics, rendering, and the control-step loop (same model, same state)
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, world.data)
    t_phys = _rate(lambda: mujoco.mj_step(model, data), n_phys, warmup=10)
    out["physics_steps_per_s"] = 1.0 / t_phys

    cam_ids = [
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, world.embodiment.cameras[c])
        for c in cams
    ]
    renderer = mujoco.Renderer(model, height=size, width=size)

    def render_three() -> None:
        for cid in cam_ids:
            renderer.update_scene(data, camera=cid)
            renderer.render()

    t_render = _rate(render_three, n_render)
    out["render_frames_per_s"] = len(cams) / t_render
    t_render_w = _rate(lambda: [world.renderer.render(data, c) for c in cams], n_render)
    out["render_wamlab_frames_per_s"] = len(cams) / t_render_w

    ctrl = np.array(world.data.ctrl)

    def bare_step() -> None:
        data.ctrl[:] = ctrl
        for _ in range(substeps):
            mujoco.mj_step(model, data)
        for cid in cam_ids:
            renderer.update_scene(data, camera=cid)
            renderer.render()

    # -- the env and its parts, interleaved with the bare loop in rounds (shared CPU: noise
    #    hits both alike); each round restarts the episode so truncation never intervenes
    rounds = 2 if quick else 4
    per = max(1, n_env // rounds)
    t_env = t_bare = 0.0
    parts = np.zeros(3)  # apply_action, observation, info + checks

    def world_parts() -> None:
        t0 = time.perf_counter()
        world.apply_action(action)
        t1 = time.perf_counter()
        world.observation()
        t2 = time.perf_counter()
        env._info()
        world.diverged()
        world.success()
        parts[:] += (t1 - t0, t2 - t1, time.perf_counter() - t2)

    env.reset(seed=0)
    world_parts()  # warm-up
    parts[:] = 0.0
    for _ in range(rounds):
        env.reset(seed=0)
        t_env += _rate(lambda: env.step(action), per, warmup=1)
        mujoco.mj_copyData(data, model, world.data)
        t_bare += _rate(bare_step, per, warmup=1)
        env.reset(seed=0)
        for _k in range(per):
            world_parts()
    t_env /= rounds
    t_bare /= rounds
    t_apply, t_obs, t_info = parts / (rounds * per)
    out["env_steps_per_s"] = 1.0 / t_env
    out["bare_loop_steps_per_s"] = 1.0 / t_bare
    out["env_overhead_x"] = t_env / t_bare
    out["env_step_ms"] = 1e3 * t_env
    out["bare_step_ms"] = 1e3 * t_bare
    out["world_apply_action_ms"] = 1e3 * t_apply
    out["world_observation_ms"] = 1e3 * t_obs
    out["world_info_calls_ms"] = 1e3 * t_info
    out["env_own_ms"] = 1e3 * (t_env - t_apply - t_obs - t_info)  # may dip below 0 from noise
    out["bare_physics_ms"] = 1e3 * substeps * t_phys
    out["bare_render_ms"] = 1e3 * t_render
    renderer.close()
    env.close()
    return out
