"""The main job: a small run end to end, its dataset, resuming after kill -9, refusals, bad objects."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from slipdiff.cli import main
from slipdiff.demo import metres_per_unit, object_points
from slipdiff.errors import SlipdiffError
from slipdiff.lerobot_io import IMAGE_KEY, import_lerobot
from slipdiff.objects import load_object
from slipdiff.pipeline import TYPICAL_SIZE, infer_units, set_units

EXE = str(Path(sys.executable).with_name("slipdiff"))


def _episodes(root):
    return json.loads((root / "dataset" / "meta" / "slipdiff_episodes.json").read_text())


def test_small_run_writes_a_dataset_that_lerobot_loads_and_a_report(tmp_path, capsys):
    big = tmp_path / "crate.stl"
    trimesh.creation.box(extents=(0.15, 0.15, 0.15)).export(big)  # wider than the hand opens
    args = ["generate", "--objects", "hex_nut", "--mesh", str(big), "--mesh", str(tmp_path / "nope.stl"),
            "--category", "container", "--units", "m", "--variants", "2", "--workers", "1", "--out", str(tmp_path / "run")]
    assert main(args) == 0
    printed = capsys.readouterr()
    assert "hex_nut" in printed.out and "crate: " in printed.err and "nope" in printed.err
    run = tmp_path / "run"
    summary = json.loads((run / "report" / "summary.json").read_text())
    assert summary["objects"]["hex_nut"]["successes"] == 2 and summary["categories"]["fastener"] == 1.0
    assert "no collision-free antipodal grasp" in summary["objects"]["crate"]["error"]
    assert set(summary["seconds_by_stage"]) >= {"deform", "transfer", "ik", "simulate", "write"}
    assert summary["episodes"] == 2 and summary["episodes_per_hour"] > 0
    page = (run / "report" / "index.html").read_text()
    assert "Table I" in page and "frames/hex_nut.png" in page and (run / "report" / "frames" / "hex_nut.png").exists()

    LeRobotDataset = import_lerobot()
    ds = LeRobotDataset("slipdiff/augmented", root=run / "dataset", delta_timestamps={"action": [0.0, 0.05, 0.1]})
    assert ds.num_episodes == 2 and ds.num_frames == 600
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True)))
    assert batch["observation.state"].shape == (4, 9) and batch["action"].shape == (4, 3, 9)
    assert batch[IMAGE_KEY].shape == (4, 3, 96, 96) and batch["episode.success"].all()
    assert {e["object"] for e in _episodes(run)} == {"hex_nut"}

    # the same command again: nothing to redo, nothing duplicated
    assert main(args) == 0
    assert len(_episodes(run)) == 2
    # another configuration into the same folder is refused
    assert main([a if a != "2" else "3" for a in args]) == 2
    assert "another configuration" in capsys.readouterr().err


def test_kill_minus_nine_leaves_a_loadable_dataset_and_the_rerun_completes(tmp_path):
    run = tmp_path / "run"
    cmd = [EXE, "generate", "--objects", "hex_nut", "hex_screw", "--variants", "2", "--workers", "1", "--out", str(run)]
    env = {**os.environ, "SLIPDIFF_REBUILD_SECONDS": "0"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run / "work" / "hex_screw").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    LeRobotDataset = import_lerobot()
    assert (run / "dataset").exists(), "the first object's dataset was built before the kill"
    first = LeRobotDataset("slipdiff/augmented", root=run / "dataset")
    assert first.num_episodes == 2
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    episodes = _episodes(run)
    keys = [(e["object"], e["variant"]) for e in episodes]
    assert len(keys) == len(set(keys)) == 4
    assert LeRobotDataset("slipdiff/augmented", root=run / "dataset").num_episodes == 4


@pytest.mark.parametrize("extent,category,unit", [(95.0, "container", "mm"), (9.5, "container", "cm"),
                                                  (0.06, "gear", "m"), (24.0, "fastener", "mm"),
                                                  (1.0, "bracket", 0.08)])
def test_units_are_inferred_from_size_and_category(extent, category, unit):
    assert infer_units(extent, category) == unit


def test_a_file_without_a_length_unit_gets_its_categorys_size_or_the_one_given(shared_meshes):
    anchor = load_object(shared_meshes / "bracket_anchor.off")  # CGAL sample data: largest extent 1.0
    anchor.category = "bracket"
    assert "no length unit fits" in set_units(anchor)
    assert metres_per_unit(anchor) == pytest.approx(TYPICAL_SIZE["bracket"], rel=1e-6)
    assert set_units(anchor, size=0.12) is None and np.ptp(object_points(anchor), 0).max() == pytest.approx(0.12)
    assert set_units(anchor, units="cm") is None and metres_per_unit(anchor) == 0.01
    with pytest.raises(SlipdiffError, match="not both"):
        set_units(anchor, units="mm", size=0.1)
    with pytest.raises(SlipdiffError, match="--size must be"):
        set_units(anchor, size=-1.0)


def test_push_goes_through_lerobot_up_to_the_network(tmp_path, monkeypatch, capsys):
    LeRobotDataset = import_lerobot()
    calls = []
    monkeypatch.setattr(LeRobotDataset, "push_to_hub", lambda self, **kw: calls.append((self.repo_id, self.num_episodes, kw)))
    run = tmp_path / "run"
    assert main(["push", str(run), "--repo-id", "me/mugs"]) == 2
    assert "not a finished dataset" in capsys.readouterr().err
    assert main(["generate", "--objects", "hex_nut", "--variants", "1", "--workers", "1", "--out", str(run)]) == 0
    assert main(["push", str(run), "--repo-id", "not-a-repo-id"]) == 2
    assert main(["push", str(run), "--repo-id", "me/mugs"]) == 0
    assert calls == [("me/mugs", 1, {"private": False, "tags": ["slipdiff", "franka_panda", "augmentation"]})]
