"""--device: auto picks CUDA only where torch sees a GPU, a missing GPU is a one-line error, and on a
GPU the solver and the IK give the CPU's answers (those tests run where a GPU is)."""

import pytest
import torch

from slipdiff.devices import resolve_device
from slipdiff.errors import SlipdiffError

gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA GPU is here")


def test_auto_is_cuda_exactly_where_torch_sees_a_gpu():
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device(None) == resolve_device("auto")
    assert resolve_device("cpu") == resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.parametrize("name,message", [("tpu", "unknown device 'tpu'"), ("meta", "'meta' is not supported")])
def test_unknown_devices_are_refused(name, message):
    with pytest.raises(SlipdiffError, match=message):
        resolve_device(name)


@no_gpu
@pytest.mark.parametrize("name", ["cuda", "cuda:1"])
def test_cuda_without_a_gpu_is_a_clear_error(name):
    with pytest.raises(SlipdiffError, match=f"--device {name}: torch sees no CUDA GPU here.*use --device cpu or auto"):
        resolve_device(name)


@gpu
def test_the_solver_and_the_ik_give_the_cpus_answers_on_the_gpu(nut_demo):
    from conftest import scaled

    from slipdiff import load_builtin
    from slipdiff.augment import augment
    from slipdiff.transfer import solve_joints, transfer

    mug = load_builtin("mug")
    on_cpu, on_gpu = (augment(mug, variants=4, seed=1, device=d, score=False).variants for d in ("cpu", "cuda"))
    for a, b in zip(on_cpu, on_gpu):
        assert b.vertices.device.type == "cpu" and a.iterations == b.iterations
        assert (a.vertices - b.vertices).abs().max() < 1e-9
    mesh, demo = nut_demo
    moved = transfer(demo, mesh, *scaled(mesh, 1.1, 1.1, 0.9))
    cpu, cuda = solve_joints(demo, moved, device="cpu"), solve_joints(demo, moved, device="cuda")
    assert cuda.q.device.type == "cpu" and bool(cuda.ok.all()) and (cpu.q - cuda.q).abs().max() < 1e-6
