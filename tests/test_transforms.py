"""Training-time augmentation: the parameter space, the augmenter, the DataLoader transform and the
behaviour-cloning policy that trains on it."""

import pickle

import numpy as np
import pytest
import torch

from slipdiff.augmenter import CANONICAL, Augmenter
from slipdiff.edits import EditError
from slipdiff.errors import SlipdiffError
from slipdiff.lerobot_io import save_demo
from slipdiff.policy import PointCloudPolicy, rollout_policy, train
from slipdiff.presets import category_preset, preset
from slipdiff.transforms import AugmentedEpisodes, AugmentedWindows, SlippageAugment


@pytest.fixture(scope="module")
def nut(nut_demo):
    mesh, demo = nut_demo
    return Augmenter(mesh, demo=demo)


def test_the_presets_are_fixed_points_of_the_parameter_space():
    names = {"wall", "inner_wall", "inner_bottom", "bottom", "rim"}
    space = category_preset("container", names)
    assert [space.edit_set(p) for p in space.points] == preset("container", names)
    assert len(space.points) == 24 and set(space.families) == {p["family"] for p in space.points}
    for p in space.points:  # every fixed point lies inside its family's ranges
        for k, (lo, hi) in space.families[p["family"]].ranges.items():
            assert lo <= p[k] <= hi
    drawn = space.draw(torch.Generator().manual_seed(0), 200)
    assert len({tuple(sorted(p.items())) for p in drawn}) == 200  # distinct
    assert drawn == space.draw(torch.Generator().manual_seed(0), 200)  # reproducible
    for p in drawn:
        for k, (lo, hi) in space.families[p["family"]].ranges.items():
            assert lo <= p[k] <= hi
        space.edit_set(p)


def test_ranges_outside_what_the_preset_allows_are_refused():
    space = category_preset("container", {"wall", "inner_wall"})
    with pytest.raises(EditError, match="outside what the container preset allows"):
        space.restricted({"height.height": (0.5, 1.2)})
    with pytest.raises(EditError, match="no family of the container preset has nope"):
        space.restricted({"nope": (0.9, 1.1)})
    with pytest.raises(EditError, match="outside what the preset allows"):
        space.edit_set({"family": "height", "height": 2.0})
    narrow = space.restricted({"height": (0.95, 1.05)})
    assert all(0.95 <= p["height"] <= 1.05 for p in narrow.draw(torch.Generator().manual_seed(1), 50) if "height" in p)


def test_a_widened_space_reaches_past_the_presets_span_and_survives_pickling():
    space = category_preset("container", {"wall", "inner_wall"})
    wide = space.widened(1.5)
    assert wide.families["height"].ranges["height"] == pytest.approx((0.7, 1.3))  # (0.8, 1.2) half as wide again
    assert wide.families["bulge"].ranges["amplitude"] == pytest.approx((-0.0875, 0.1375))
    assert pickle.loads(pickle.dumps(wide)).families["height"].ranges == wide.families["height"].ranges
    heights = [p["height"] for p in wide.draw(torch.Generator().manual_seed(2), 200) if p["family"] == "height"]
    assert min(heights) < 0.8 and max(heights) > 1.2  # beyond every fixed point
    wide.edit_set({"family": "height", "height": 1.29})
    with pytest.raises(EditError, match="outside what the preset allows"):
        space.edit_set({"family": "height", "height": 1.29})
    with pytest.raises(EditError, match="reach = 0.5: the space can only be widened"):
        space.widened(0.5)


def test_an_augmenter_applies_the_same_params_the_same_way_and_survives_pickling(nut):
    params = nut.get_params(torch.Generator().manual_seed(0), 3)
    first = nut.episodes(params)
    again = pickle.loads(pickle.dumps(nut)).episodes(params)  # a worker's copy, factorisations rebuilt
    for a, b in zip(first, again):
        assert a["params"] == b["params"] and torch.equal(a["action"], b["action"])
        assert torch.allclose(a["observation.object_points"], b["observation.object_points"])
    e = first[0]
    T = nut.demo.steps
    assert e["observation.state"].shape == (T, 9) and e["action"].shape == (T, 9)
    assert e["observation.object_pose"].shape == (T, 7) and e["observation.object_points"].shape == (T, 256, 3)
    assert set(e["verdict"]) == {"ik", "collision", "cone", "shape", "ok"}
    # the points ride with the object: at the start they are where the object's pose puts them
    centre = e["observation.object_points"][0].mean(0)
    assert float((centre[:2] - e["observation.object_pose"][0, :2]).norm()) < 0.02
    # the actions lead the states by one frame
    assert float((e["action"][:-1, :7] - e["observation.state"][1:, :7]).abs().max()) < 1e-5


def test_the_transform_in_a_dataloader_with_two_workers_is_reproducible_per_seed(nut):
    def first_batch(seed):
        transform = SlippageAugment(nut, seed=seed)
        loader = torch.utils.data.DataLoader(AugmentedEpisodes(transform, 4), batch_size=2, num_workers=2,
                                             collate_fn=list)
        return next(iter(loader))

    a, b, c = first_batch(0), first_batch(0), first_batch(1)
    assert [e["params"] for e in a] == [e["params"] for e in b]
    assert all(torch.equal(x["action"], y["action"]) for x, y in zip(a, b))
    assert [e["params"] for e in a] != [e["params"] for e in c]  # another seed, other shapes


def test_windows_from_a_refreshed_pool(nut):
    transform = SlippageAugment(nut, seed=0)
    windows = list(AugmentedWindows(transform, horizon=8, pool=2, refresh=3, windows=7))
    assert len(windows) == 7
    w = windows[0]
    assert w["action"].shape == (8, 9) and w["action_is_pad"].shape == (8,) and w["observation.state"].shape == (9,)
    assert w["observation.object_points"].shape == (256, 3)
    assert transform.redrawn >= 0


def test_a_transform_over_a_dataset_that_is_no_source_demo_is_refused(tmp_path, nut_demo):
    mesh, demo = nut_demo
    (tmp_path / "plain").mkdir()
    with pytest.raises(SlipdiffError, match="not a source demo"):
        SlippageAugment(tmp_path / "plain")
    with pytest.raises(SlipdiffError, match="unknown category"):
        Augmenter(mesh, "spoon")
    # a source demo written by `slipdiff demo --out` is taken, with its own demo
    root = save_demo(demo, tmp_path / "nut_source", mesh=mesh)
    transform = SlippageAugment(root)
    assert transform.augmenter.demo.steps == demo.steps and transform.augmenter.category == "fastener"


def test_a_policy_trains_on_the_transform_and_runs_closed_loop(nut):
    torch.manual_seed(0)
    transform = SlippageAugment(nut, seed=0)
    loader = torch.utils.data.DataLoader(AugmentedWindows(transform, horizon=4, pool=2, refresh=64), batch_size=16)
    policy = PointCloudPolicy(horizon=4)
    losses = train(policy, loader, 150, progress=False)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])  # it learns
    job, points = nut.jobs([{"family": "canonical"}])[0]
    rollout, verdict = rollout_policy(policy, job, points, nut.demo.joints[0])
    assert rollout.qpos.shape == (nut.demo.steps, 9) and verdict.cause in (None, "no_force_closure", "slip_lift",
                                                                           "slip_transport", "placement")


@pytest.mark.parametrize("relative", [True, False])
def test_the_policy_reproduces_the_chunks_it_was_fitted_on_in_the_data_units(relative):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    state = torch.rand(32, 9, generator=g) + torch.tensor([0.0, 0.5, 0.0, -2.0, 0.0, 2.0, 0.8, 0.02, 0.02])
    steps = torch.arange(1, 5, dtype=torch.float32)[None, :, None]
    action = state[:, None] + 0.01 * steps * torch.linspace(-1, 1, 9)  # moving on, each joint its own way
    batch = {"observation.state": state, "action": action, "frame_index": torch.randint(0, 300, (32,), generator=g),
             "observation.object_points": torch.rand(32, 16, 3, generator=g)}
    policy = PointCloudPolicy(horizon=4, relative=relative, state_noise=0.0)
    train(policy, [batch], 400, progress=False)
    chunk = policy.act(state, batch["observation.object_points"], batch["frame_index"])
    assert (chunk - action).abs().mean() < 0.1 * (action - state[:, None]).abs().mean()


def test_the_experiment_runs_end_to_end_in_its_quick_form(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "training" / "experiment.py"
    proc = subprocess.run([sys.executable, str(script), "--out", str(tmp_path), "--quick", "--workers", "0"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["held_out"]) == {"source_only", "generated", "on_the_fly", "pose_only"}
    assert all(0.0 <= r <= 1.0 for r in results["held_out"].values()) and results["seeds"] == 1
    # the shapes where the source demo fails are looked for in the held-out draw and 2 more
    assert results["hard_shapes"]["hex_nut"]["draws"] == 3 and set(results["hard"]) == set(results["held_out"])
    assert all(r is None or 0.0 <= r <= 1.0 for r in results["hard"].values())
    assert "fastener_hex_nut" in results["per_mesh"]  # the real nut of ../shared/meshes is a held-out shape
    assert (tmp_path / "table.md").exists() and (tmp_path / "plot.png").exists()
    assert (tmp_path / "policies" / "hex_nut-on_the_fly-0" / "model.pt").exists()
    # the same policies judged again, without training: the same verdicts
    proc = subprocess.run([sys.executable, str(script), "--out", str(tmp_path), "--quick", "--evaluate-only"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["evaluate_only"] and again["per_mesh"] == results["per_mesh"]


def test_train_bc_trains_on_a_lerobot_dataset_and_saves_a_checkpoint(tmp_path, nut_demo):
    import json
    import subprocess
    import sys
    from pathlib import Path

    mesh, demo = nut_demo
    root = save_demo(demo, tmp_path / "source", mesh=mesh)
    script = Path(__file__).resolve().parents[1] / "training" / "train_bc.py"
    proc = subprocess.run([sys.executable, str(script), "--dataset", str(root), "--out", str(tmp_path / "run"),
                           "--steps", "30", "--batch", "16"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["steps"] == 30 and len(json.loads((tmp_path / "run" / "losses.json").read_text())) == 30
    from slipdiff.policy import load_policy
    assert load_policy(tmp_path / "run").horizon == 10
    bad = subprocess.run([sys.executable, str(script), "--dataset", str(tmp_path), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "train_bc: error:" in bad.stderr


@pytest.mark.parametrize("script, args", [
    ("experiment.py", ["--out", "x", "--hard-draws", "-1"]),
    ("experiment.py", ["--out", "x", "--seeds", "0"]),
    ("train_bc.py", ["--augment", "mug", "--out", "x", "--steps", "0"]),
])
def test_the_training_scripts_refuse_counts_out_of_range_before_any_work(tmp_path, script, args):
    import subprocess
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "training" / script
    proc = subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and f"argument {args[-2]}: must be at least" in proc.stderr
    assert not (tmp_path / "x").exists()


def test_the_dataset_cards_are_current():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "datasets" / "cards.py"
    proc = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_source_demo_is_told_apart_where_it_does_not_carry_over():
    """The experiment's shapes that ask a policy to adapt: the mug's own demo, replayed unchanged,
    passes the judge on the mug and fails on the mug 28 % taller (whose transferred demo holds)."""
    from slipdiff.sim.validate import demo_carries_over, run_job

    aug = Augmenter("mug", reach=1.5)
    (same, _), (taller, _) = aug.jobs([{"family": CANONICAL}, {"family": "height", "height": 1.28}])
    assert demo_carries_over(aug.demo, same)
    assert not demo_carries_over(aug.demo, taller)
    assert run_job(taller)[0].success
