"""A behaviour-cloning policy that sees the robot's state and the object's points, its training loop,
and its closed-loop evaluation in MuJoCo with the judge of the main job.

`PointCloudPolicy`: a PointNet encoder of the object's surface points (shared MLP, max-pool) and an
MLP of the robot state and the frame index, then an MLP head that predicts an action chunk (the next
`horizon` joint and finger targets), as ACT and diffusion policy predict chunks. Inputs and outputs are normalised with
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

from .errors import SlipdiffError
from .lerobot_io import POINTS_KEY

STATE_KEY, ACTION_KEY, TIME_KEY = "observation.state", "action", "frame_index"
EPISODE_FRAMES = 300  # the demonstrations' timeline (15 s at 20 Hz): the policy sees t / EPISODE_FRAMES


class PointCloudPolicy(nn.Module):
    """(state (B, 9), object points (B, P, 3), frame index (B,)) -> action chunk (B, horizon, 9).

    The frame index tells the policy where it is in the timeline: while the hand holds still (the
    fingers closing, the part settling) the state alone does not say when to lift. It enters as
    Fourier features, so that the policy can switch sharply from one phase to the next. relative:
    the chunk is predicted as offsets from the observed state (what to do, not where the arm ends
    up on this shape), as UMI and diffusion policy's relative actions; `act` adds the state back."""

    def __init__(self, horizon: int = 10, state_dim: int = 9, action_dim: int = 9, width: int = 256,
                 state_noise: float = 0.003, relative: bool = True, frequencies: int = 8):
        super().__init__()
        # noise on the observed state while training (rad, m): closed loop the policy sees states a
        # little off the demonstrations', and learns to steer back to them (DART-style)
        self.horizon, self.action_dim, self.state_noise = horizon, action_dim, state_noise
        self.relative, self.frequencies = relative, frequencies
        self.points = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, width))
        self.state = nn.Sequential(nn.Linear(state_dim + 1 + 2 * frequencies, 128), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(width + 128, 512), nn.ReLU(), nn.Linear(512, 512), nn.ReLU(),
                                  nn.Linear(512, horizon * action_dim))
        for name, shape in (("state_mean", (state_dim,)), ("state_std", (state_dim,)), ("action_mean", (horizon, action_dim)),
                            ("action_std", (horizon, action_dim)), ("points_mean", (3,))):
            self.register_buffer(name, torch.zeros(shape) if "mean" in name else torch.ones(shape))
        self.register_buffer("points_std", torch.ones(()))

    def _time(self, frame: torch.Tensor, dtype) -> torch.Tensor:
        t = frame.to(dtype)[:, None] / EPISODE_FRAMES
        k = torch.arange(1, self.frequencies + 1, dtype=dtype, device=frame.device) * math.pi
        return torch.cat([t, torch.sin(k * t), torch.cos(k * t)], -1)

    def forward(self, state: torch.Tensor, points: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """Normalised action chunk (B, horizon, action_dim)."""
        s = (state - self.state_mean) / self.state_std
        p = (points - self.points_mean) / self.points_std
        features = torch.cat([self.points(p).amax(dim=1), self.state(torch.cat([s, self._time(frame, s.dtype)], -1))], -1)
        return self.head(features).view(-1, self.horizon, self.action_dim)

    def _targets(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """What the network predicts for `actions` (B, horizon, 9): offsets from the state, or the actions."""
        return actions - state[:, None] if self.relative else actions

    @torch.no_grad()
    def act(self, state: torch.Tensor, points: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """Action chunks (B, horizon, action_dim) in the data's units."""
        chunk = self(state, points, frame) * self.action_std + self.action_mean
        return chunk + state[:, None] if self.relative else chunk

    def loss(self, batch: dict) -> torch.Tensor:
        """Mean absolute error on the normalised actions, padded steps left out."""
        state = batch[STATE_KEY] + self.state_noise * torch.randn_like(batch[STATE_KEY])
        target = (self._targets(batch[ACTION_KEY], state) - self.action_mean) / self.action_std
        error = (self(state, batch[POINTS_KEY], batch[TIME_KEY]) - target).abs().mean(-1)
        keep = ~batch["action_is_pad"] if "action_is_pad" in batch else torch.ones_like(error, dtype=torch.bool)
        return (error * keep).sum() / keep.sum().clamp_min(1)

    def fit_normalisation(self, batches) -> None:
        """Means and spreads of state, action (per step of the chunk) and points from a few batches of
        the training data."""
        states, actions, points = [], [], []
        for b in batches:
            states.append(b[STATE_KEY])
            actions.append(self._targets(b[ACTION_KEY], b[STATE_KEY]))
            points.append(b[POINTS_KEY].reshape(-1, 3))
        for name, x in (("state", torch.cat(states)), ("action", torch.cat(actions))):
            getattr(self, f"{name}_mean").copy_(x.mean(0))
            getattr(self, f"{name}_std").copy_(x.std(0).clamp_min(1e-3))
        p = torch.cat(points)
        self.points_mean.copy_(p.mean(0))
        self.points_std.copy_((p - p.mean(0)).norm(dim=1).mean().clamp_min(1e-3))


def batches_to(batch: dict, device) -> dict:
    return {k: v.to(device) for k, v in batch.items() if k in (STATE_KEY, ACTION_KEY, POINTS_KEY, TIME_KEY, "action_is_pad")}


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
        losses.append(loss.item())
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
    rollout and the verdict of the main job's judge (on `job.contacts`: None skips the contacts check),
    its phases read from the rollout: a policy need not keep the demonstration's clock (closing and
    lifting a second early is no failure), only do what the judge asks."""
    from .sim import ObjectModel, build_scene
    from .sim.criteria import Verdict, judge, phases_from_heights
    from .sim.replay import run

    scene = build_scene(ObjectModel(job.parts), job.start, finger_friction=job.friction)
    points = torch.as_tensor(local_points, dtype=torch.float32)
    plan: list = []

    def command(t, out):
        if not plan:
            pose = torch.as_tensor(out.object_poses[t - 1], dtype=torch.float32)
            world = points @ pose[:3, :3].T + pose[:3, 3]
            state = torch.as_tensor(out.qpos[t - 1], dtype=torch.float32)
            frame = torch.tensor([t - 1], device=device)
            chunk = policy.act(state[None].to(device), world[None].to(device), frame)[0].cpu().numpy()
            plan.extend(chunk[:execute])
        a = plan.pop(0)
        return a[:7], float(a[7:].mean())

    policy.eval()
    rollout = run(scene, start_state[:7], float(start_state[7:].mean()), len(job.phase), command, fps=job.fps)
    heights = rollout.object_poses[:, 2, 3]
    phases = phases_from_heights(heights)
    if phases is None:
        return rollout, Verdict(False, "slip_lift", {"lift_m": float(heights.max() - heights[0])})
    return rollout, judge(rollout, phases, job.contacts, job.goal, job.centre, job.friction)


class EpisodeWindows(torch.utils.data.Dataset):
    """Behaviour-cloning windows of a LeRobot dataset (read once through `LeRobotDataset` into memory):
    item i is frame i's observation and its action chunk of `horizon` steps, padded past the end of
    its episode and flagged in action_is_pad, as delta_timestamps gives them. The dataset needs
    observation.object_points (those of `slipdiff generate` and `slipdiff demo --out` have them)."""

    def __init__(self, root, horizon: int = 10, *, repo_id: str = "slipdiff/dataset", only_success: bool = True):
        from .lerobot_io import open_dataset

        ds = open_dataset(root, repo_id)
        frames = ds.hf_dataset.with_format("numpy")
        if POINTS_KEY not in frames.column_names:
            raise SlipdiffError(f"{root}: the dataset has no {POINTS_KEY}; make it with `slipdiff generate` or "
                             "`slipdiff demo NAME --out DIR`")
        keep = np.ones(len(frames), bool)
        if only_success and "episode.success" in frames.column_names:
            keep = np.asarray(frames["episode.success"]).reshape(-1).astype(bool)
        self.state = torch.as_tensor(np.asarray(frames[STATE_KEY]))
        self.points = torch.as_tensor(np.asarray(frames[POINTS_KEY]))
        self.actions = torch.as_tensor(np.asarray(frames[ACTION_KEY]))
        self.frame = torch.as_tensor(np.asarray(frames[TIME_KEY]))
        episode = np.asarray(frames["episode_index"])
        last = np.zeros_like(episode)
        for e in np.unique(episode):
            last[episode == e] = np.flatnonzero(episode == e).max()
        self.last = torch.as_tensor(last)
        self.index = torch.as_tensor(np.flatnonzero(keep))
        self.horizon = horizon
        self.episodes = int(len(np.unique(episode[keep])))

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        t = int(self.index[i])
        steps = torch.arange(t, t + self.horizon)
        pad = steps > self.last[t]
        return {STATE_KEY: self.state[t], POINTS_KEY: self.points[t], TIME_KEY: self.frame[t],
                ACTION_KEY: self.actions[torch.minimum(steps, self.last[t])], "action_is_pad": pad}


def save_policy(policy: PointCloudPolicy, out, config: dict, losses: list[float]) -> None:
    """OUT/model.pt (weights and normalisation), OUT/config.json (what made it), OUT/losses.json."""
    from pathlib import Path

    from .atomic import write_atomic, write_json

    out = Path(out)
    write_atomic(out / "model.pt", lambda tmp: torch.save(policy.state_dict(), tmp))
    write_json(out / "config.json", {"horizon": policy.horizon, "state_noise": policy.state_noise,
                                     "relative": policy.relative, "frequencies": policy.frequencies, **config})
    write_json(out / "losses.json", [round(x, 6) for x in losses])


def load_policy(out) -> PointCloudPolicy:
    """The policy `save_policy` wrote to OUT."""
    import json
    from pathlib import Path

    config = json.loads((Path(out) / "config.json").read_text())
    policy = PointCloudPolicy(config["horizon"], state_noise=config["state_noise"], relative=config["relative"],
                              frequencies=config["frequencies"])
    policy.load_state_dict(torch.load(Path(out) / "model.pt", weights_only=True))
    return policy
