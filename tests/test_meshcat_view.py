import mujoco
import numpy as np
import pytest

from wamlab.viz.meshcat_view import MeshcatView, geom_primitives

XML = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba=".5 .5 .5 1"/>
    <geom name="hidden" type="box" size=".1 .1 .1" group="3"/>
    <body name="box" pos="0 0 1"><freejoint/>
      <geom name="b" type="box" size=".1 .2 .3" rgba="1 0 0 1"/>
      <geom name="c" type="capsule" size=".05 .2" pos=".3 0 0"/>
      <geom name="m" type="mesh" mesh="tet"/>
    </body>
  </worldbody>
</mujoco>
"""


class FakeNode:
    def __init__(self, log, path):
        self.log, self.path = log, path

    def set_object(self, geometry, material=None):
        self.log.setdefault("objects", {})[self.path] = geometry

    def set_transform(self, T):
        self.log.setdefault("transforms", {})[self.path] = np.array(T)

    def delete(self):
        self.log.setdefault("deleted", []).append(self.path)


class FakeVis:
    def __init__(self):
        self.log = {}

    def __getitem__(self, path):
        return FakeNode(self.log, path)


def test_mirror_and_stream_poses():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    vis = FakeVis()
    view = MeshcatView(model, vis)
    objects = vis.log["objects"]
    assert not any("hidden" in p for p in objects)  # group 3 skipped
    assert sum("/c/" in p for p in objects) == 3  # capsule = cylinder + 2 spheres
    box = next(g for p, g in objects.items() if p.endswith("/b"))
    assert box.lengths == pytest.approx([0.2, 0.4, 0.6])
    mesh = next(g for p, g in objects.items() if p.endswith("/m"))
    assert mesh.vertices.shape[1] == 3 and mesh.faces.shape == (4, 3)
    data.qpos[:3] = [0.5, -0.25, 2.0]
    mujoco.mj_forward(model, data)
    view.update(data)
    T = vis.log["transforms"]["wamlab/bodies/box"]
    np.testing.assert_allclose(T[:3, 3], [0.5, -0.25, 2.0])
    np.testing.assert_allclose(T[:3, :3], data.xmat[1].reshape(3, 3))


def test_capsule_parts_sit_at_the_ends():
    model = mujoco.MjModel.from_xml_string(XML)
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "c")
    parts = {name: T for name, _, T in geom_primitives(model, g)}
    assert parts["top"][2, 3] == pytest.approx(0.2) and parts["bottom"][2, 3] == pytest.approx(-0.2)


def test_overlays_validate_shapes():
    model = mujoco.MjModel.from_xml_string(XML)
    view = MeshcatView(model, FakeVis())
    view.set_arrows("flow", np.zeros((5, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="flow"):
        view.set_arrows("flow", np.zeros((5, 3)), np.ones((4, 3)))
    with pytest.raises(ValueError, match="127.0.0.1"):
        MeshcatView(model, host="0.0.0.0")
