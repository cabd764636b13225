"""The Franka Emika Panda with the Franka hand, from the URDF that the `pybullet` package ships.

One description serves both users: a pytorch-kinematics serial chain from the base to the tool-centre
frame (`panda_grasptarget`, between the finger pads, 0.105 m below the hand), and a MuJoCo spec built
from the same URDF with position actuators. The hand closes along its y axis and approaches along z.

The IK's inner loop needs the TCP pose and Jacobian of thousands of configurations per iteration;
pytorch-kinematics' general tree code spends about 6 ms per 1000. `Panda.jacobian` therefore runs a
fused serial-chain product over the joint offsets that pytorch-kinematics parsed (about 10x faster,
checked against pytorch-kinematics in the tests); link poses for collision checks come from
pytorch-kinematics itself.
"""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import torch

from .errors import SlipdiffError

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
TCP_LINK = "panda_grasptarget"
HAND_LINK = "panda_hand"
MAX_OPENING = 0.08  # m, finger pad to finger pad
# A comfortable configuration above the table, the start of every demonstration and the IK seed.
HOME = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785)
# Finger pad geometry in the TCP frame (from the Franka hand drawing): pads are 18 mm wide (x) and
# 20 mm long (z), centred on the TCP.
PAD_HALF_WIDTH = 0.009
PAD_HALF_LENGTH = 0.010


def _package_dir() -> str:
    try:
        import pybullet_data
    except ImportError:  # pragma: no cover - a dependency of the package
        raise SlipdiffError("the Panda model comes from the 'pybullet' package; pip install pybullet") from None
    return os.path.join(pybullet_data.getDataPath(), "franka_panda")


def collision_mesh_path(part: str) -> str:
    """A collision mesh that ships with the URDF: 'finger' or 'hand'."""
    return os.path.join(_package_dir(), "meshes", "collision", f"{part}.obj")


@functools.cache
def panda_urdf() -> str:
    """The Panda URDF with absolute mesh paths and without the tags neither parser knows."""
    root_dir = _package_dir()
    tree = ET.parse(os.path.join(root_dir, "panda.urdf"))
    for link in tree.getroot().iter("link"):
        for contact in link.findall("contact"):
            link.remove(contact)
        for collision in link.findall("collision"):
            for material in collision.findall("material"):
                collision.remove(material)
    for mesh in tree.getroot().iter("mesh"):
        mesh.set("filename", mesh.get("filename").replace("package://", root_dir + "/"))
    return ET.tostring(tree.getroot(), encoding="unicode")


@dataclass
class Panda:
    """Kinematics of the arm to the tool-centre frame, as torch tensors of one dtype and device."""

    chain: object  # pytorch_kinematics.SerialChain, base -> TCP
    lower: torch.Tensor  # (7,) joint limits, rad
    upper: torch.Tensor
    home: torch.Tensor  # (7,)
    offsets: torch.Tensor  # (8, 4, 4): parent frame -> joint frame at q = 0 for the 7 joints, then -> TCP
    axes: torch.Tensor  # (7, 3) joint axes in their joint frames

    @property
    def dtype(self) -> torch.dtype:
        return self.lower.dtype

    @property
    def device(self) -> torch.device:
        return self.lower.device

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """TCP poses (..., 4, 4) in the base frame for joint angles (..., 7); differentiable."""
        shape = q.shape[:-1]
        return self._chain_product(q.reshape(-1, 7))[0].reshape(*shape, 4, 4)

    def link_poses(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every link's pose (B, 4, 4) for joint angles (B, 7)."""
        return {name: t.get_matrix() for name, t in self.chain.forward_kinematics(q, end_only=False).items()}

    def jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Geometric Jacobian (B, 6, 7) in the base frame (linear rows first) and the TCP pose (B, 4, 4)."""
        pose, origins, axes = self._chain_product(q)
        linear = torch.linalg.cross(axes, pose[:, None, :3, 3] - origins, dim=-1)
        return torch.cat([linear, axes], -1).transpose(1, 2), pose

    def _chain_product(self, q: torch.Tensor):
        """TCP pose (B, 4, 4), joint origins (B, 7, 3) and world joint axes (B, 7, 3)."""
        T = torch.eye(4, dtype=q.dtype, device=q.device).expand(q.shape[0], 4, 4)
        joints = self.offsets[:7] @ _axis_rotations(self.axes, q)  # (B, 7, 4, 4)
        origins, axes = [], []
        for i in range(7):
            T = T @ joints[:, i]
            origins.append(T[:, :3, 3])
            axes.append(T[:, :3, :3] @ self.axes[i])
        return T @ self.offsets[7], torch.stack(origins, 1), torch.stack(axes, 1)

    def random_configurations(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n joint configurations drawn uniformly within the limits."""
        u = torch.rand(n, 7, generator=generator, dtype=self.dtype).to(self.device)
        return self.lower + u * (self.upper - self.lower)

    def within_limits(self, q: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(-1)


@functools.cache
def load_panda(dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> Panda:
    """The Panda chain (cached per dtype and device)."""
    import pytorch_kinematics as pk

    chain = pk.build_serial_chain_from_urdf(panda_urdf(), TCP_LINK).to(dtype=dtype, device=device)
    lower, upper = (torch.as_tensor(x, dtype=dtype, device=device) for x in chain.get_joint_limits())
    # Joint frames at q = 0 from pytorch-kinematics; consecutive ratios are the fixed offsets.
    zero = chain.forward_kinematics(torch.zeros(1, 7, dtype=dtype, device=device), end_only=False)
    frames = [torch.eye(4, dtype=dtype, device=device)]
    frames += [zero[f"panda_link{i}"].get_matrix()[0] for i in range(1, 8)] + [zero[TCP_LINK].get_matrix()[0]]
    offsets = torch.stack([torch.linalg.solve(a, b) for a, b in zip(frames[:-1], frames[1:])])
    axes = torch.stack([j.axis.to(dtype=dtype, device=device) for j in chain.get_joints()])
    return Panda(chain, lower, upper, torch.tensor(HOME, dtype=dtype, device=device), offsets, axes)


def _axis_rotations(axes: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """(B, J, 4, 4) rotations by `angles` (B, J) about the unit `axes` (J, 3) (Rodrigues)."""
    c, s = torch.cos(angles)[..., None, None], torch.sin(angles)[..., None, None]
    zero = torch.zeros_like(axes[:, 0])
    K = torch.stack([torch.stack([zero, -axes[:, 2], axes[:, 1]], -1),
                     torch.stack([axes[:, 2], zero, -axes[:, 0]], -1),
                     torch.stack([-axes[:, 1], axes[:, 0], zero], -1)], -2)  # (J, 3, 3)
    R = torch.eye(3, dtype=axes.dtype, device=axes.device) + s * K + (1 - c) * (K @ K)
    out = torch.zeros(*angles.shape, 4, 4, dtype=axes.dtype, device=axes.device)
    out[..., :3, :3] = R
    out[..., 3, 3] = 1.0
    return out


# Position-actuator gains (N m / rad and N m s / rad) per arm joint, after the Franka's own joint
# impedance defaults; fingers are driven to the commanded half-opening with a force limit per finger.
ARM_KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
ARM_KV = (450, 450, 350, 350, 200, 200, 200)
FINGER_KP = 4000.0
FINGER_FORCE = 35.0  # N per finger: the hand's continuous force, 70 N in all
# A closing command aims this far (m per finger) inside the object, so the squeeze is about
# FINGER_KP * GRIP_SQUEEZE = FINGER_FORCE per finger whatever the object's width.
GRIP_SQUEEZE = FINGER_FORCE / FINGER_KP


def panda_spec():
    """A `mujoco.MjSpec` of the Panda (collision meshes, gravity compensated, position actuators, TCP site).

    Actuators: 7 arm joints (rad) then 2 fingers (m of travel each, 0 closed .. 0.04 open; targets down to
    -GRIP_SQUEEZE so that a closed hand squeezes thin parts too).
    """
    import mujoco

    urdf = panda_urdf().replace(
        "<robot name=\"panda\">",
        "<robot name=\"panda\"><mujoco><compiler strippath=\"false\" discardvisual=\"true\" "
        "fusestatic=\"false\" inertiafromgeom=\"true\"/></mujoco>", 1)
    spec = mujoco.MjSpec.from_string(urdf)
    for body in spec.bodies:
        if body.name.startswith("panda"):
            body.gravcomp = 1.0
    for geom in spec.geoms:
        geom.density = 1000.0  # links are gravity compensated; their mass only sets the dynamics
    for name, kp, kv in zip(ARM_JOINTS, ARM_KP, ARM_KV):
        joint = spec.joint(name)
        joint.damping = [1.0, 0.0, 0.0]
        joint.armature = 0.1
        act = spec.add_actuator(name=name + "_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.forcerange = [-87 if kp > 3000 else -12, 87 if kp > 3000 else 12]
        act.forcelimited = True
    for name in FINGER_JOINTS:
        spec.joint(name).damping = [20.0, 0.0, 0.0]
        act = spec.add_actuator(name=name + "_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=FINGER_KP)
        act.ctrlrange = [-GRIP_SQUEEZE, MAX_OPENING / 2]
        act.ctrllimited = True
        act.forcerange = [-FINGER_FORCE, FINGER_FORCE]
        act.forcelimited = True
    # the TCP is a frame to read, not a thing to see: in site group 3, which cameras do not draw (they
    # draw 0-2 by default; before run format 8 the wrist camera saw it as a grey bead between the fingers)
    spec.body(TCP_LINK).add_site(name="tcp", size=[0.005, 0, 0], group=3)
    return spec
