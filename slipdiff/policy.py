"""A behaviour-cloning policy that sees the robot's state and the object's points, its training loop,
and its closed-loop evaluation in MuJoCo with the judge of the main job.

`PointCloudPolicy`: a PointNet encoder of the object's surface points (shared MLP, max-pool) and an
MLP of the robot state, then an MLP head that predicts an action chunk (the next `horizon` joint and
finger targets), as ACT and diffusion policy predict chunks. Inputs and outputs are normalised with
statistics of the training data (`fit_normalisation`). It trains on any loader of LeRobot-style
batches: a `LeRobotDataset` with delta_timestamps on "action" (a dataset of `slipdiff generate` or
`slipdiff demo --out`), or `slipdiff.transforms.AugmentedWindows`.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from .lerobot_io import POINTS_KEY

STATE_KEY, ACTION_KEY = "observation.state", "action"


class PointCloudPolicy(nn.Module):
    """(state (B, 9), object points (B, P, 3)) -> action chunk (B, horizon, 9)."""

    def __init__(self, horizon: int = 10, state_dim: int = 9, action_dim: int = 9, width: int = 256,
                 state_noise: float = 0.003):
        super().__init__()
        # noise on the observed state while training (rad, m): closed loop the policy sees states a
        # little off the demonstrations', and learns to steer back to them (DART-style)
        self.horizon, self.action_dim, self.state_noise = horizon, action_dim, state_noise
        self.points = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, width))
        self.state = nn.Sequential(nn.Linear(state_dim, 64), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(width + 64, 512), nn.ReLU(), nn.Linear(512, 512), nn.ReLU(),
                                  nn.Linear(512, horizon * action_dim))
        for name, size in (("state_mean", state_dim), ("state_std", state_dim), ("action_mean", action_dim),
                           ("action_std", action_dim), ("points_mean", 3)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))
        self.register_buffer("points_std", torch.ones(()))

    def forward(self, state: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Normalised action chunk (B, horizon, action_dim)."""
        s = (state - self.state_mean) / self.state_std
        p = (points - self.points_mean) / self.points_std
        features = torch.cat([self.points(p).amax(dim=1), self.state(s)], -1)
        return self.head(features).view(-1, self.horizon, self.action_dim)

    @torch.no_grad()
    def act(self, state: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Action chunks (B, horizon, action_dim) in the data's units."""
        return self(state, points) * self.action_std + self.action_mean

    def loss(self, batch: dict) -> torch.Tensor:
        """Mean absolute error on the normalised actions, padded steps left out."""
        target = (batch[ACTION_KEY] - self.action_mean) / self.action_std
        state = batch[STATE_KEY] + self.state_noise * torch.randn_like(batch[STATE_KEY])
        error = (self(state, batch[POINTS_KEY]) - target).abs().mean(-1)
        keep = ~batch["action_is_pad"] if "action_is_pad" in batch else torch.ones_like(error, dtype=torch.bool)
        return (error * keep).sum() / keep.sum().clamp_min(1)

    def fit_normalisation(self, batches) -> None:
        """Means and spreads of state, action and points from a few batches of the training data."""
        states, actions, points = [], [], []
        for b in batches:
            states.append(b[STATE_KEY])
            actions.append(b[ACTION_KEY].reshape(-1, self.action_dim))
            points.append(b[POINTS_KEY].reshape(-1, 3))
        for name, x in (("state", torch.cat(states)), ("action", torch.cat(actions))):
            getattr(self, f"{name}_mean").copy_(x.mean(0))
            getattr(self, f"{name}_std").copy_(x.std(0).clamp_min(1e-3))
        p = torch.cat(points)
        self.points_mean.copy_(p.mean(0))
        self.points_std.copy_((p - p.mean(0)).norm(dim=1).mean().clamp_min(1e-3))


def batches_to(batch: dict, device) -> dict:
    return {k: v.to(device) for k, v in batch.items() if k in (STATE_KEY, ACTION_KEY, POINTS_KEY, "action_is_pad")}


def train(policy: PointCloudPolicy, loader, steps: int, *, lr: float = 1e-3, device="cpu", progress: bool = True,
          log=None) -> list[float]:
    """`steps` gradient steps of AdamW with a cosine schedule over batches of `loader` (cycled);
    returns the loss of every step. The normalisation is fitted on the first 20 batches."""
    policy.to(device)
    stream = (batches_to(b, device) for b in itertools.chain.from_iterable(itertools.repeat(loader)))
    first = [next(stream) for _ in range(min(20, steps))]
    policy.fit_normalisation(first)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda k: 0.5 * (1 + math.cos(math.pi * k / steps)))
    losses = []
    bar = tqdm(range(steps), desc="train", disable=not progress)
    for step in bar:
        batch = first[step] if step < len(first) else next(stream)
        loss = policy.loss(batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        losses.append(float(loss))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
            if log is not None:
                log(step, float(np.mean(losses[-50:])))
    return losses


def rollout_policy(policy: PointCloudPolicy, job, local_points: np.ndarray, start_state: np.ndarray, *,
                   execute: int = 5, device="cpu"):
    """Run the policy closed loop on `job`'s object (a `sim.validate.Job`: its parts, start, goal and
    timeline): every `execute` frames it sees the measured state and the object's points where the
    simulation has the object, and its chunk's first `execute` actions are commanded. Returns the
    rollout and the verdict of the main job's judge (on `job.contacts`: None skips the contacts check)."""
    from .sim import ObjectModel, build_scene
    from .sim.criteria import judge
    from .sim.replay import run

    scene = build_scene(ObjectModel(job.parts), job.start, finger_friction=job.friction)
    points = torch.as_tensor(local_points, dtype=torch.float32)
    plan: list = []

    def command(t, out):
        if not plan:
            pose = torch.as_tensor(out.object_poses[t - 1], dtype=torch.float32)
            world = points @ pose[:3, :3].T + pose[:3, 3]
            state = torch.as_tensor(out.qpos[t - 1], dtype=torch.float32)
            chunk = policy.act(state[None].to(device), world[None].to(device))[0].cpu().numpy()
            plan.extend(chunk[:execute])
        a = plan.pop(0)
        return a[:7], float(a[7:].mean())

    policy.eval()
    rollout = run(scene, start_state[:7], float(start_state[7:].mean()), len(job.phase), command, fps=job.fps)
    return rollout, judge(rollout, job.phases, job.contacts, job.goal, job.centre, job.friction)
