"""Where the torch paths run: `device="auto" | "cpu" | "cuda" | "cuda:N"` (or a torch.device).

The solver (its factorisations included), the Panda's kinematic chain and the IK live on that device;
what comes back to the rest of the pipeline (MuJoCo, the dataset writer) is copied to the CPU once per
batch of variants, never per iteration.
"""

from __future__ import annotations

import torch

from .errors import SlipdiffError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """The torch device for `device`: "auto" (or None) is CUDA where torch sees a GPU, else the CPU;
    "cuda" without a GPU is a one-line error."""
    if isinstance(device, torch.device):
        name = str(device)
    else:
        name = "auto" if device is None else str(device).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        out = torch.device(name)
    except RuntimeError:
        raise SlipdiffError(f"unknown device {device!r}; choose auto, cpu or cuda (cuda:N for a given GPU)") from None
    if out.type not in ("cpu", "cuda"):
        raise SlipdiffError(f"device {name!r} is not supported; choose auto, cpu or cuda")
    if out.type == "cuda":
        if not torch.cuda.is_available():
            raise SlipdiffError(f"--device {name}: torch sees no CUDA GPU here (torch {torch.__version__}, "
                                f"CUDA build {torch.version.cuda or 'none'}); use --device cpu or auto")
        if out.index is not None and out.index >= torch.cuda.device_count():
            raise SlipdiffError(f"--device {name}: there are only {torch.cuda.device_count()} CUDA GPUs "
                                f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    return out
