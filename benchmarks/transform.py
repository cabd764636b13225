"""Training-time augmentation: the cost of a new augmented episode, and whether a training loop waits
on the loader.

1. Seconds per new augmented episode (the built-in mug, 300 frames: deformation, Stage 1 and 2,
   pre-simulation checks, IK, object points) with the caches warm, in one process on one core
   (torch threads 1), in batches of --batch drawn at once (shapes of one family share a solve).
2. Loader samples per second: `AugmentedWindows` (pool 16, a new episode every --refresh windows) in a
   DataLoader with 2 workers, batches of 64, no training.
3. Training samples per second of the policy (`slipdiff.policy.PointCloudPolicy`, batches of 64) on
   batches already in memory, and then the same training fed by that loader: the share of each step
   spent waiting for the next batch.
Last line: one JSON object.
Run: python benchmarks/transform.py [--object mug] [--batch 16] [--refresh 512]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from slipdiff.policy import PointCloudPolicy, batches_to
from slipdiff.transforms import AugmentedWindows, SlippageAugment

HORIZON, BATCH = 10, 64


def per_episode(transform: SlippageAugment, batch: int, rounds: int = 3) -> float:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        transform.many(batch, index=0)  # warm: factorisations, demo, parts
        t = time.perf_counter()
        for k in range(rounds):
            transform.many(batch, index=1 + k)
        return (time.perf_counter() - t) / (rounds * batch)
    finally:
        torch.set_num_threads(threads)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--object", default="mug")
    parser.add_argument("--batch", type=int, default=16, help="episodes drawn and solved together")
    parser.add_argument("--refresh", type=int, default=512, help="windows a worker serves between two new episodes")
    parser.add_argument("--steps", type=int, default=150, help="training steps timed")
    args = parser.parse_args()
    transform = SlippageAugment(args.object, seed=0)
    seconds = per_episode(transform, args.batch)
    print(f"new episode: {seconds:.3f} s (one core, batches of {args.batch})", flush=True)

    windows = AugmentedWindows(transform, HORIZON, pool=16, refresh=args.refresh)
    loader = torch.utils.data.DataLoader(windows, batch_size=BATCH, num_workers=2, persistent_workers=True)
    stream = iter(loader)
    first = [next(stream) for _ in range(20)]  # the workers' first pools are made here
    t = time.perf_counter()
    n = sum(len(next(stream)["action"]) for _ in range(args.steps))
    loader_rate = n / (time.perf_counter() - t)
    print(f"loader: {loader_rate:.0f} windows/s", flush=True)

    policy = PointCloudPolicy(HORIZON)
    policy.fit_normalisation(first)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=1e-3)

    def step(batch):
        loss = policy.loss(batches_to(batch, "cpu"))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    t = time.perf_counter()
    for k in range(args.steps):
        step(first[k % len(first)])
    train_rate = args.steps * BATCH / (time.perf_counter() - t)
    print(f"training, batches in memory: {train_rate:.0f} samples/s", flush=True)
    waited = trained = 0.0
    for _ in range(args.steps):
        t0 = time.perf_counter()
        batch = next(stream)
        t1 = time.perf_counter()
        step(batch)
        waited, trained = waited + t1 - t0, trained + time.perf_counter() - t1
    fed_rate = args.steps * BATCH / (waited + trained)
    print(f"training fed by the loader: {fed_rate:.0f} samples/s, {100 * waited / (waited + trained):.1f} % of the time "
          "waiting for a batch", flush=True)
    print(json.dumps({"object": args.object, "seconds_per_episode": round(seconds, 4), "episode_batch": args.batch,
                      "loader_samples_per_s": round(loader_rate, 1), "train_samples_per_s": round(train_rate, 1),
                      "train_fed_samples_per_s": round(fed_rate, 1), "wait_share": round(waited / (waited + trained), 4),
                      "refresh": args.refresh, "workers": 2, "batch_size": BATCH, "redrawn": transform.redrawn}))


if __name__ == "__main__":
    main()
