"""The Panda: one URDF, two kinematic models that agree, and the fused chain product against pytorch-kinematics."""

import mujoco
import numpy as np
import roma
import torch

from slipdiff.robot import ARM_JOINTS, FINGER_JOINTS, GRIP_SQUEEZE, MAX_OPENING, load_panda, panda_spec


def test_pytorch_kinematics_and_mujoco_agree_on_the_tcp():
    panda = load_panda()
    model = panda_spec().compile()
    data = mujoco.MjData(model)
    q = panda.random_configurations(50, torch.Generator().manual_seed(3))
    T = panda.fk(q).numpy()
    addr = [model.joint(n).qposadr[0] for n in ARM_JOINTS]
    for i in range(len(q)):
        data.qpos[:] = 0
        data.qpos[addr] = q[i].numpy()
        mujoco.mj_kinematics(model, data)
        site = data.site("tcp")
        assert np.abs(site.xpos - T[i, :3, 3]).max() < 1e-6
        R = torch.as_tensor(site.xmat.reshape(3, 3).T @ T[i, :3, :3])
        assert roma.rotmat_to_rotvec(R).norm() < 1e-5


def test_fused_chain_matches_pytorch_kinematics():
    panda = load_panda()
    q = panda.random_configurations(64, torch.Generator().manual_seed(4))
    J, pose = panda.jacobian(q)
    J_pk, pose_pk = panda.chain.jacobian(q, ret_eef_pose=True)
    assert torch.allclose(J, J_pk, atol=1e-12)
    assert torch.allclose(pose, pose_pk, atol=1e-12)
    assert torch.allclose(panda.fk(q), pose_pk, atol=1e-12)


def test_spec_has_the_actuators_and_the_hand():
    model = panda_spec().compile()
    assert model.nu == 9
    names = [model.actuator(i).name for i in range(model.nu)]
    assert names[:7] == [n + "_act" for n in ARM_JOINTS] and names[7:] == [n + "_act" for n in FINGER_JOINTS]
    assert np.allclose(model.actuator_ctrlrange[7], [-GRIP_SQUEEZE, MAX_OPENING / 2])
    panda = load_panda()
    assert torch.all(panda.lower < panda.home) and torch.all(panda.home < panda.upper)
