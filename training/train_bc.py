"""Train a behaviour-cloning policy (slipdiff.policy.PointCloudPolicy: the robot state and the object's
points in, an action chunk out) on LeRobot datasets, or on slipdiff's transform on the fly.

    python training/train_bc.py --dataset out/dataset --out runs/generated
    python training/train_bc.py --augment mug --out runs/on_the_fly          # SlippageAugment, 2 workers
    python training/train_bc.py --augment mug_source/ --out runs/on_the_fly  # from a source demo folder

Datasets are read through LeRobotDataset (those of `slipdiff generate` and `slipdiff demo --out`,
which carry observation.object_points). Writes OUT/model.pt, OUT/config.json and OUT/losses.json;
shows a progress bar with the loss. Uses a GPU when there is one (--device).
"""

from __future__ import annotations

import argparse
import sys

import torch

from slipdiff.cli import at_least
from slipdiff.devices import resolve_device
from slipdiff.errors import SlipdiffError
from slipdiff.policy import EpisodeWindows, PointCloudPolicy, save_policy, train
from slipdiff.transforms import AugmentedWindows, SlippageAugment


def loader_for(args) -> torch.utils.data.DataLoader:
    if args.augment:
        windows = AugmentedWindows(SlippageAugment(args.augment, category=args.category, seed=args.seed + 1000),
                                   args.horizon, pool=16, refresh=args.refresh)
        return torch.utils.data.DataLoader(windows, batch_size=args.batch, num_workers=args.workers,
                                           persistent_workers=args.workers > 0)
    data = torch.utils.data.ConcatDataset([EpisodeWindows(root, args.horizon) for root in args.dataset])
    generator = torch.Generator().manual_seed(args.seed)
    return torch.utils.data.DataLoader(data, batch_size=args.batch, shuffle=True, drop_last=len(data) >= args.batch,
                                       generator=generator)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--dataset", action="append", help="a LeRobot dataset folder (repeatable)")
    source.add_argument("--augment", help="on the fly: a built-in name, a mesh file (with --category) or a source-demo folder")
    p.add_argument("--category", help="the category of an --augment mesh file")
    p.add_argument("--out", required=True, help="where the checkpoint, config.json and losses.json go")
    p.add_argument("--steps", type=at_least(1), default=2000)
    p.add_argument("--batch", type=at_least(1), default=64)
    p.add_argument("--horizon", type=at_least(1), default=10, help="the action chunk's length (frames)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=at_least(0), default=2, help="DataLoader workers for --augment")
    p.add_argument("--refresh", type=at_least(1), default=512, help="windows between two new augmented episodes per worker")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto")
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
        torch.manual_seed(args.seed)
        policy = PointCloudPolicy(args.horizon)
        losses = train(policy, loader_for(args), args.steps, lr=args.lr, device=device,
                       log=lambda step, loss: print(f"step {step}: loss {loss:.4f}", file=sys.stderr) if step % 500 == 0 else None)
        save_policy(policy.cpu(), args.out, {k: v for k, v in vars(args).items() if k != "out"}, losses)
    except (SlipdiffError, ValueError) as exc:
        print(f"train_bc: error: {exc}", file=sys.stderr)
        return 2
    print(f"trained {args.steps} steps, last loss {sum(losses[-50:]) / len(losses[-50:]):.4f}; wrote {args.out}/model.pt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
