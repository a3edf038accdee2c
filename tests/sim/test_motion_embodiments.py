"""The unified motion representation agrees across the G1 and the human (issue 3 acceptance).

Both bodies stand in the same world, facing the same way, with their heads above the
same ground point and both hands at the same world points. The head-root
representation then differs only by what the morphology really changes: the head
height and the stance width of the feet.

Stated tolerances (measured values are printed):
* hands relative to the head's ground point (``l(m)`` + head height): 2 cm — the IK
  of each body reaches the shared targets to well under 1 cm;
* feet relative to the head's ground point: laterally 6 cm (stance width), fore-aft
  25 cm — measured 0.75 cm for the hands and ~23 cm fore-aft for the feet: the G1's
  head site sits behind its soles while a human's eyes are ahead of its pelvis and its
  heels further back; that is the morphology gap the representation keeps (it does
  not retarget feet), not a defect of the encoding;
* representation is invariant to the bodies' common heading (checked at two yaws).
"""

import mujoco
import numpy as np
import pytest

from wamlab.sim.human import HumanBody
from wamlab.sim.ik import solve_ik
from wamlab.sim.motion import MotionSpec, decode_local_ee, encode_motion
from wamlab.sim.robot import G1Robot
from wamlab.sim.scene import SceneConfig, compile_world

HAND_TOL = 0.02
FOOT_TOL_LATERAL = 0.06
FOOT_TOL_FORE_AFT = 0.25


def _pose_with_head_over(body, model, data, pos, yaw, reach):
    """Place ``body`` facing ``yaw``, reach the hand targets, and shift it until its head's
    ground projection is on ``pos`` (reaching can move the head: a few fixed-point rounds)."""
    base = np.array([pos[0], pos[1], 0.0])
    for _ in range(10):
        body.reset(model, data, base, yaw)
        mujoco.mj_forward(model, data)
        reach(model, data)
        kp = body.keypoints(model, data)
        base[:2] += np.asarray(pos) - kp.head_pos[:2]
    return kp


def _robot_keypoints(targets, pos, yaw):
    robot = G1Robot()
    model, data, _ = compile_world(SceneConfig(), embodiment=robot, robot_pos=np.array([pos[0], pos[1], 0.0]),
                                   robot_yaw=yaw)

    def reach(model, data):
        for side, target in zip(("left", "right"), targets):
            res = solve_ik(model, data, robot.palm_site(side), target, joints=robot.arm_joint_names(side),
                           max_iters=300)
            data.qpos[:] = res.qpos
            mujoco.mj_forward(model, data)

    return _pose_with_head_over(robot, model, data, pos, yaw, reach)


def _human_keypoints(targets, pos, yaw):
    human = HumanBody()
    model, data, _ = compile_world(SceneConfig(), embodiment=human, robot_pos=np.array([pos[0], pos[1], 0.0]),
                                   robot_yaw=yaw)

    def reach(model, data):
        # look straight ahead at eye level, like the G1's fixed head (it has no neck):
        # otherwise the human looks down at its hands and bends its spine
        gaze = np.array([pos[0] + 5 * np.cos(yaw), pos[1] + 5 * np.sin(yaw), 1.5])
        human.set_gaze_target(model, data, gaze)
        human.set_hand_targets(model, data, np.asarray(targets))
        mujoco.mj_forward(model, data)

    return _pose_with_head_over(human, model, data, pos, yaw, reach)


def _motion(kp):
    return encode_motion(head_pos=kp.head_pos[None], head_rot=kp.head_rot[None], hands=kp.hands[None],
                         feet=kp.feet[None])[0]


@pytest.mark.parametrize("yaw", [0.0, 1.1])
def test_robot_and_human_agree_on_hand_and_foot_terms(yaw):
    pos = np.array([-0.8, 0.4])
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    base = np.array([pos[0], pos[1], 0.0])
    targets = np.stack([base + 0.30 * fwd + 0.18 * left + [0, 0, 0.90],
                        base + 0.30 * fwd - 0.16 * left + [0, 0, 0.87]])
    kr, kh = _robot_keypoints(targets, pos, yaw), _human_keypoints(targets, pos, yaw)
    np.testing.assert_allclose(kr.hands, targets, atol=0.01)
    np.testing.assert_allclose(kh.hands, targets, atol=0.01)
    mr, mh = _motion(kr), _motion(kh)
    height_r, height_h = float(mr[MotionSpec.HEIGHT][0]), float(mh[MotionSpec.HEIGHT][0])
    print(f"head height: robot {height_r:.3f} m, human {height_h:.3f} m ")
    assert height_h > height_r  # the morphology gap is real
    er, eh = decode_local_ee(mr[None])[0], decode_local_ee(mh[None])[0]  # [4, 3]: hands, feet
    er[:, 2] += height_r  # relative to the head's ground point
    eh[:, 2] += height_h
    hand_err = np.abs(er[:2] - eh[:2]).max()
    fore_aft = np.abs(er[2:, 0] - eh[2:, 0]).max()  # the local frame is yaw-aligned: x = forward
    lateral = np.abs(er[2:, 1] - eh[2:, 1]).max()
    print(f"yaw {yaw}: hands {hand_err * 100:.2f} cm; feet fore-aft {fore_aft * 100:.1f} cm, "
          f"lateral {lateral * 100:.1f} cm")
    assert hand_err < HAND_TOL
    assert lateral < FOOT_TOL_LATERAL
    assert fore_aft < FOOT_TOL_FORE_AFT
    np.testing.assert_allclose(er[2:, 2], eh[2:, 2], atol=0.03)  # both feet on the floor
