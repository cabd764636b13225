"""A process that has rendered with MuJoCo can still import torch's compiler stack (triton), as a
worker does that runs rollouts and then prepares the next object."""

import subprocess
import sys

RENDER_THEN_COMPILER = """
import mujoco
from slipdiff.sim import build_scene  # noqa: F401  (what a rollout worker imports first)
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 16, 16)
r.update_scene(d)
assert r.render().shape == (16, 16, 3)
import roma, torch._dynamo  # noqa: E401,F401  (what preparing an object imports)
print("alive")
"""


def test_rendering_then_importing_torch_compile_does_not_crash():
    proc = subprocess.run([sys.executable, "-c", RENDER_THEN_COMPILER], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "alive", proc.stderr[-2000:]
