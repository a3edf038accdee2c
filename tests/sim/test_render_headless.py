import os
import subprocess
import sys

SCRIPT = """
import mujoco  # imported first, before MUJOCO_GL is set by anyone
from wamlab.sim.render import Renderer
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 2"/>'
    '<geom type="box" size=".2 .2 .2" rgba="1 0 0 1"/>'
    '<camera name="c" pos="0 -1 0" xyaxes="1 0 0 0 0 1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
with Renderer(m, ["c"]) as r:
    img = r.render(d, "c").rgb
assert img.shape == (64, 64, 3) and img[32, 32, 0] > 2 * img[32, 32, 1], img[32, 32]
print("rendered")
"""


def test_renders_headless_even_when_mujoco_is_imported_first():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "rendered" in proc.stdout
