"""The main job: a small run end to end, its dataset, resuming after kill -9, refusals, bad objects."""

import io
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

from slipdiff import lerobot_io, pipeline
from slipdiff.cli import main
from slipdiff.demo import metres_per_unit, object_points
from slipdiff.errors import SlipdiffError
from slipdiff.lerobot_io import IMAGE_KEY, WRIST_KEY, episode_rows, import_lerobot
from slipdiff.objects import load_object
from slipdiff.packed import PackedArrays, read_arrays, work_file
from slipdiff.pipeline import TYPICAL_SIZE, infer_units, replay_episode, set_units

EXE = str(Path(sys.executable).with_name("slipdiff"))


def _episodes(root):
    return json.loads((root / "dataset" / "meta" / "slipdiff_episodes.json").read_text())


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A run on the built-in nut (2 variants, 64-pixel cameras) with two meshes that cannot be used."""
    tmp = tmp_path_factory.mktemp("run")
    big = tmp / "crate.stl"
    trimesh.creation.box(extents=(0.15, 0.15, 0.15)).export(big)  # wider than the hand opens
    args = ["generate", "--objects", "hex_nut", "--mesh", str(big), "--mesh", str(tmp / "nope.stl"),
            "--category", "container", "--units", "m", "--variants", "2", "--workers", "1", "--image-size", "64",
            "--out", str(tmp / "run")]
    proc = subprocess.run([EXE, *args[0:]], capture_output=True, text=True)
    return tmp / "run", args, proc


def test_a_small_run_writes_a_dataset_that_lerobot_loads_and_a_report(small_run, capsys):
    run, args, proc = small_run
    # two of the three requested objects failed: the run says which and exits non-zero
    assert proc.returncode == 2 and "hex_nut" in proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith("slipdiff: ")]
    assert len(errors) == 2 and "crate: " in errors[0] and "nope: " in errors[1] and "Traceback" not in proc.stderr
    assert "libx264" not in proc.stderr and "mp4 @" not in proc.stderr  # the encoder's statistics stay quiet
    summary = json.loads((run / "report" / "summary.json").read_text())
    nut = summary["objects"]["hex_nut"]
    assert nut["successes"] == 2 and summary["categories"]["fastener"] == 1.0
    assert nut["strict_success_rate"] == 1.0 and sum(nut["grasps"].values()) == 2
    assert set(nut["grasps"]) == {"kept", "adjusted", "raised", "replaced"}
    assert "no collision-free antipodal grasp" in summary["objects"]["crate"]["error"]
    assert set(summary["seconds_by_stage"]) >= {"deform", "transfer", "ik", "simulate", "write"}
    assert summary["episodes"] == 2 and summary["episodes_per_hour"] > 0 and summary["dataset"]["episodes"] == 2
    page = (run / "report" / "index.html").read_text()
    assert "Table I" in page and "frames/hex_nut.png" in page and (run / "report" / "frames" / "hex_nut.png").exists()
    assert page.count("<tr class=ok>") == 2 and "arctan(1)" in page and "observation.images.wrist" in page
    assert summary["backend"]["device"] == ("cuda" if torch.cuda.is_available() else "cpu")  # --device auto
    assert f"deformation and IK on {summary['backend']['device']}" in page

    info = json.loads((run / "dataset" / "meta" / "info.json").read_text())
    assert {"observation.images.front", "observation.images.wrist"} <= set(info["features"])
    meta = json.loads((run / "dataset" / "meta" / "slipdiff.json").read_text())
    assert meta["kind"] == "augmented" and meta["format"] == 2 and "frame t + 1" in meta["action"]
    LeRobotDataset = import_lerobot()
    ds = LeRobotDataset("slipdiff/augmented", root=run / "dataset", delta_timestamps={"action": [0.0, 0.05, 0.1]})
    assert ds.num_episodes == 2 and ds.num_frames == 600
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True)))
    assert batch["observation.state"].shape == (4, 9) and batch["action"].shape == (4, 3, 9)
    assert batch[IMAGE_KEY].shape == (4, 3, 64, 64) and batch[WRIST_KEY].shape == (4, 3, 64, 64)
    assert batch["episode.success"].all()
    # the cameras are videos that decode to what was rendered, up to the codec's loss
    assert info["features"][IMAGE_KEY]["dtype"] == "video" and meta["images"] == "video"
    with read_arrays(work_file(run, "hex_nut", 0)) as e:
        rendered = e["images_front"][[10, 150]].astype(np.float32) / 255
    decoded = np.stack([ds[t][IMAGE_KEY].permute(1, 2, 0).numpy() for t in (10, 150)])
    assert np.abs(decoded - rendered).mean() < 0.02 < np.abs(decoded - rendered[::-1]).mean()
    from torchcodec.decoders import VideoDecoder  # every frame is in the videos: none dropped by the encoder

    for key in (IMAGE_KEY, WRIST_KEY):
        videos = sorted((run / "dataset" / "videos" / key).rglob("*.mp4"))
        assert sum(VideoDecoder(str(v)).metadata.num_frames for v in videos) == info["total_frames"] == 600
    assert {e["object"] for e in _episodes(run)} == {"hex_nut"}
    assert all(e["grasp"] in ("kept", "adjusted", "raised", "replaced") and "lift_m" in e["figures"] for e in _episodes(run))
    for path in [run / "config.json", run / "report" / "summary.json", run / "report" / "index.html",
                 work_file(run, "hex_nut", 0), run / "report" / "variants" / "hex_nut" / "variant_000.ply",
                 *(run / "dataset" / "videos").rglob("*.mp4")]:
        assert path.stat().st_mode & 0o777 == 0o644, path  # the usual permissions, not a temporary file's 0600

    # the same command again: nothing to redo, nothing duplicated
    assert main(args) == 2
    assert len(_episodes(run)) == 2
    # the same run with PNG frames rewrites its dataset from the finished episodes
    assert main(args + ["--images", "png"]) == 2
    info = json.loads((run / "dataset" / "meta" / "info.json").read_text())
    assert info["features"][IMAGE_KEY]["dtype"] == "image" and len(_episodes(run)) == 2
    assert main(args) == 2  # and back to videos, for the tests below
    # another configuration into the same folder is refused
    assert main([a if a != "2" else "3" for a in args]) == 2
    assert "another configuration (variants 2 there, 3 now); choose another --out" in capsys.readouterr().err


def test_actions_are_the_next_targets_and_replay_open_loop_to_the_same_verdict(small_run, capsys):
    run, _, _ = small_run
    rows = episode_rows(import_lerobot()("slipdiff/augmented", root=run / "dataset"), 0)
    state, action = np.asarray(rows["observation.state"]), np.asarray(rows["action"])
    step = np.abs(np.diff(state[:, :7], axis=0)).mean()
    ahead = np.abs(action[:-1, :7] - state[1:, :7]).mean()  # what frame t commands is where frame t + 1 is
    behind = np.abs(action[:-1, :7] - state[:-1, :7]).mean()
    assert step > 1e-3 and ahead < 0.1 * step and behind > 0.5 * step
    replayed = replay_episode(run, 0)
    assert replayed["replayed"] == replayed["recorded"] == {"success": True, "cause": None}
    assert replayed["object_path_drift_m"] < 0.01
    assert main(["replay", str(run), "--episode", "1"]) == 0
    assert "replayed open loop validated" in capsys.readouterr().out
    assert main(["replay", str(run / "dataset")]) == 2  # the dataset's folder, not the run's
    assert f"is the run's dataset; replay takes the run's folder, the --out of slipdiff generate: {run}" in capsys.readouterr().err


def test_plain_lerobot_and_torchvision_import_and_iterate_the_dataset_in_two_workers(small_run):
    run, _, _ = small_run
    script = f"""
import torch, torchvision
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("slipdiff/augmented", root={str(run / "dataset")!r}, delta_timestamps={{"action": [0.0, 0.05]}})
loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=2)
batches = [b for _, b in zip(range(3), loader)]
print(torchvision.__version__, len(batches), tuple(batches[0]["observation.images.wrist"].shape))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[1:] == ["3", "(8,", "3,", "64,", "64)"]


def test_a_frame_read_before_the_workers_start_does_not_break_their_decoding(small_run):
    """A user looks at a sample, then trains with DataLoader workers: lerobot's decoder cache, with its
    open file, is inherited by the forked workers (lerobot issue #2488), which then decode garbage
    ("Could not push packet to decoder"). With slipdiff's LeRobot import each worker opens its own."""
    run, _, _ = small_run
    script = f"""
import torch
from slipdiff.lerobot_io import import_lerobot
ds = import_lerobot()("slipdiff/augmented", root={str(run / "dataset")!r})
first = ds[0]["observation.images.front"]
loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=2, generator=torch.Generator().manual_seed(0))
batches = [b for _, b in zip(range(8), loader)]
print(len(batches), tuple(first.shape))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["8", "(3,", "64,", "64)"]


def test_lerobots_own_trainer_runs_on_a_generated_dataset(small_run, tmp_path):
    run, _, _ = small_run
    exe = str(Path(sys.executable).with_name("lerobot-train"))
    proc = subprocess.run([exe, "--dataset.repo_id=slipdiff/augmented", f"--dataset.root={run / 'dataset'}",
                           "--policy.type=act", "--policy.device=cpu", "--policy.pretrained_backbone_weights=null",
                           "--policy.push_to_hub=false", "--wandb.enable=false", "--steps=2", "--batch_size=2",
                           "--num_workers=0", f"--output_dir={tmp_path / 'train'}"], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "End of training" in proc.stderr + proc.stdout
    assert (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_kill_minus_nine_leaves_a_loadable_dataset_and_the_rerun_completes(tmp_path, backend):
    run = tmp_path / "run"
    cmd = [EXE, "generate", "--objects", "hex_nut", "hex_screw", "--variants", "2", "--workers", "1", "--out", str(run),
           "--backend", backend, "--image-size", "32"]
    env = {**os.environ, "SLIPDIFF_REBUILD_SECONDS": "0"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run / "dataset").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)  # the first object's dataset swapped in: the second object is on its way
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "killed while running"
    LeRobotDataset = import_lerobot()
    first = LeRobotDataset("slipdiff/augmented", root=run / "dataset")
    assert first.num_episodes == 2 and {e["object"] for e in _episodes(run)} == {"hex_nut"}
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    episodes = _episodes(run)
    keys = [(e["object"], e["variant"]) for e in episodes]
    assert len(keys) == len(set(keys)) == 4
    assert LeRobotDataset("slipdiff/augmented", root=run / "dataset").num_episodes == 4
    assert len(list(run.glob(".dataset-*"))) == 1  # the killed run's unfinished build was cleared away
    assert keys == sorted(keys, key=lambda key: (["hex_nut", "hex_screw"].index(key[0]), key[1]))


def test_episodes_finished_by_an_earlier_run_take_their_place_in_variant_order(tmp_path):
    """The writer gets each episode as its rollout finishes, and those an earlier run finished where they
    belong: a rerun that has only the middle variant to redo writes the variants in order."""
    from slipdiff.pipeline import Source, generate

    run = tmp_path / "run"
    generate([Source("hex_nut")], run, variants=3, image_size=0, progress=False)
    work_file(run, "hex_nut", 1).unlink()
    summary = generate([Source("hex_nut")], run, variants=3, image_size=0, progress=False)
    assert summary["episodes"] == 3 and work_file(run, "hex_nut", 1).exists()
    assert [e["variant"] for e in _episodes(run)] == [0, 1, 2]
    assert import_lerobot()("slipdiff/augmented", root=run / "dataset").num_episodes == 3


def test_episodes_handed_to_the_writer_in_memory_make_the_dataset_their_work_files_make(tmp_path, monkeypatch):
    """The writer takes a finished episode's arrays as they were stored, and reads the work file back
    once EPISODES_IN_MEMORY queued episodes hold theirs (0 here): both ways hand the writer the same
    episodes, and the datasets hold the same frames."""
    read, written, episode, add = [], [], pipeline._episode, lerobot_io.EpisodeWriter.add
    monkeypatch.setattr(pipeline, "_episode", lambda arrays, *rest: read.append(type(arrays)) or episode(arrays, *rest))
    monkeypatch.setattr(lerobot_io.EpisodeWriter, "add", lambda self, ep: written.append(ep) or add(self, ep))
    pipeline.generate([pipeline.Source("hex_nut")], tmp_path / "memory", variants=2, image_size=32, progress=False)
    assert read == [dict, dict]
    monkeypatch.setattr(pipeline, "EPISODES_IN_MEMORY", 0)
    pipeline.generate([pipeline.Source("hex_nut")], tmp_path / "files", variants=2, image_size=32, progress=False)
    assert read[2:] == [PackedArrays] * 2
    assert len(written) == 4
    for memory, files in zip(written[:2], written[2:]):
        assert memory.keys() == files.keys() and memory["images"].keys() == files["images"].keys() == {"front", "wrist"}
        for key, value in memory.items():
            if key == "images":
                for camera, frames in value.items():
                    assert np.array_equal(frames, files["images"][camera]), camera
            else:
                assert np.array_equal(value, files[key]) if isinstance(value, np.ndarray) else value == files[key], key
    LeRobotDataset = import_lerobot()
    memory, files = (LeRobotDataset("slipdiff/augmented", root=tmp_path / run / "dataset") for run in ("memory", "files"))
    assert memory.num_frames == files.num_frames == 600
    for i in (0, 299, 300, 599):
        a, b = memory[i], files[i]
        assert a.keys() == b.keys()
        for key, value in a.items():
            if key in (IMAGE_KEY, WRIST_KEY):  # each decoded from its own encoding of the same frames
                assert (value - b[key]).abs().max() <= 4 / 255, (key, i, float((value - b[key]).abs().max()))
            else:
                assert torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key], (key, i)


def test_each_objects_report_frames_are_drawn_once_though_the_report_is_rewritten_after_every_object(tmp_path,
                                                                                                     monkeypatch):
    from slipdiff import pipeline, report

    drawn, draw = [], report.filmstrip
    monkeypatch.setattr(report, "filmstrip", lambda rows, path, **kw: drawn.append(Path(path).stem) or draw(rows, path, **kw))
    pipeline.generate([pipeline.Source("hex_nut"), pipeline.Source("l_bracket")], tmp_path / "run", variants=1,
                      image_size=16, progress=False)
    assert drawn == ["hex_nut", "l_bracket"]
    page = (tmp_path / "run" / "report" / "index.html").read_text()
    assert "frames/hex_nut.png" in page and "frames/l_bracket.png" in page


def test_a_jobs_renderer_has_room_for_the_geoms_its_cameras_draw_and_frames_as_mujocos_default_room(tmp_path, monkeypatch):
    """run_job's renderer holds room for the model's own geoms only (MuJoCo's default room of 10000
    costs half of making one): the frames come out as with MuJoCo's default, pixel for pixel."""
    import mujoco

    from slipdiff.sim import validate

    config = pipeline.Config([{"name": "l_bracket"}], variants=1, image_size=32)
    prepared = pipeline.prepare_object(pipeline.Source("l_bracket"), tmp_path, config)
    job = prepared.todo[1][2]
    rooms, renderer = [], mujoco.Renderer

    def made(model, height, width, **room):
        rooms.append(room.get("max_geom", 10000))
        return renderer(model, height, width, **room)

    monkeypatch.setattr(validate.mujoco, "Renderer", made)
    _, sized = validate.run_job(job)
    monkeypatch.setattr(validate.mujoco, "Renderer", lambda model, height, width, **room: renderer(model, height, width))
    _, default = validate.run_job(job)
    assert rooms[0] < 100
    for camera in ("front", "wrist"):
        assert np.array_equal(sized.images[camera], default.images[camera]), camera


def test_the_canonical_rollout_renders_the_reports_moments_only_and_the_same_frames_as_a_full_render(tmp_path):
    """The canonical object's rollout is no episode: its cameras render the report's five moments,
    which come out as a render of every frame has them, on the same physics; its work file says which."""
    from dataclasses import replace

    from slipdiff.sim.validate import run_job

    config = pipeline.Config([{"name": "hex_nut"}], variants=1, image_size=16)
    prepared = pipeline.prepare_object(pipeline.Source("hex_nut"), tmp_path / "prepare", config)
    (b, _, job, _, _), (variant, _, variant_job, _, _) = prepared.todo
    assert (b, variant) == (0, 1) and np.array_equal(job.image_frames, np.unique(prepared.moments))
    assert variant_job.image_frames is None
    (_, moments_only), (_, every_frame) = run_job(job), run_job(replace(job, image_frames=None))
    assert np.array_equal(moments_only.qpos, every_frame.qpos)
    for camera in ("front", "wrist"):
        assert moments_only.images[camera].shape == (5, 16, 16, 3)
        assert np.array_equal(moments_only.images[camera], every_frame.images[camera][prepared.moments]), camera
    run = tmp_path / "run"
    pipeline.generate([pipeline.Source("hex_nut")], run, variants=1, image_size=16, progress=False)
    with read_arrays(work_file(run, "hex_nut")) as canonical:
        assert canonical["images_front"].shape[0] == 5 and np.array_equal(canonical["image_frames"], canonical["moments"])
    with read_arrays(work_file(run, "hex_nut", 0)) as episode:
        assert episode["images_front"].shape[0] == len(episode["state"]) and "image_frames" not in episode.files
    assert (run / "report" / "frames" / "hex_nut.png").exists()


def test_a_run_with_one_camera_renders_stores_and_writes_that_camera_only(tmp_path):
    run = tmp_path / "run"
    summary = pipeline.generate([pipeline.Source("hex_nut")], run, variants=1, image_size=16, cameras=["wrist"],
                                progress=False)
    assert summary["episodes"] == 1
    with read_arrays(work_file(run, "hex_nut", 0)) as e:
        assert "images_wrist" in e.files and "images_front" not in e.files and e["images_wrist"].shape[1:] == (16, 16, 3)
    info = json.loads((run / "dataset" / "meta" / "info.json").read_text())
    assert info["features"][WRIST_KEY]["dtype"] == "video" and IMAGE_KEY not in info["features"]
    assert json.loads((run / "dataset" / "meta" / "slipdiff.json").read_text())["cameras"] == [WRIST_KEY]
    frame = import_lerobot()("slipdiff/augmented", root=run / "dataset")[0]
    assert frame[WRIST_KEY].shape == (3, 16, 16) and IMAGE_KEY not in frame
    assert json.loads((run / "config.json").read_text())["cameras"] == ["wrist"]
    assert (run / "report" / "frames" / "hex_nut.png").exists()
    # both cameras in either order are one configuration
    pipeline.generate([pipeline.Source("hex_nut")], tmp_path / "both", variants=1, image_size=0, cameras=["wrist", "front"],
                      progress=False)
    both = json.loads((tmp_path / "both" / "config.json").read_text())["cameras"]
    assert both == ["front", "wrist"] == pipeline.Config([]).cameras


def test_a_folder_of_another_configuration_is_refused_naming_what_differs_and_a_corrupt_one_as_corrupt(tmp_path):
    from dataclasses import asdict

    config = pipeline.Config([{"name": "hex_nut"}])
    (tmp_path / "config.json").write_text(json.dumps({**asdict(config), "cameras": ["front"], "old": 1}))
    with pytest.raises(SlipdiffError, match=r"another configuration \(cameras \['front'\] there, \['front', 'wrist'\] now; "
                                            r"old 1 there, None now\); choose another --out or remove it"):
        pipeline._check_config(tmp_path, config)
    for text in ("{not json", "[1, 2]"):
        (tmp_path / "config.json").write_text(text)
        with pytest.raises(SlipdiffError, match="config.json is corrupt; remove"):
            pipeline._check_config(tmp_path, config)


@pytest.mark.parametrize("cameras", [["side"], [], ["front", "front"]])
def test_cameras_that_are_not_the_scenes_each_once_are_refused_before_any_work(tmp_path, cameras):
    with pytest.raises(SlipdiffError, match="--cameras must name each camera once, from front, wrist"):
        pipeline.generate([pipeline.Source("hex_nut")], tmp_path / "run", cameras=cameras, progress=False)
    assert not (tmp_path / "run").exists()


def test_a_long_run_writes_its_episodes_again_fewer_times_than_it_has_episodes(tmp_path, monkeypatch):
    """Swapped in after every object (REBUILD_SECONDS 0) only once the episodes have doubled, so the
    builds after the swaps write fewer episodes again than the dataset has (4 objects, 1 episode each:
    swaps after 1 and 2 episodes, 3 written again; a swap after every object wrote 6 again)."""
    added, add = [], lerobot_io.EpisodeWriter.add
    monkeypatch.setattr(lerobot_io.EpisodeWriter, "add", lambda writer, ep: added.append(ep["object"]) or add(writer, ep))
    monkeypatch.setattr(pipeline, "REBUILD_SECONDS", 0.0)
    names = ["hex_nut", "hex_screw", "l_bracket", "plate"]
    summary = pipeline.generate([pipeline.Source(n) for n in names], tmp_path / "run", variants=1, image_size=0,
                                progress=False)
    assert summary["episodes"] == 4
    assert added == ["hex_nut", "hex_nut", "hex_screw", "hex_nut", "hex_screw", "l_bracket", "plate"]
    assert [e["object"] for e in _episodes(tmp_path / "run")] == names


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


def test_an_object_whose_edit_sets_all_fold_it_is_named_in_the_run_not_a_crash(tmp_path, monkeypatch):
    """The differential's arm folded under 20 of its 24 bracket edit sets: a mesh under all of them
    gets no variants, and the main job says so for that object (the job itself goes on)."""
    from slipdiff import pipeline
    from slipdiff.augment import Augmentation

    folded = {"edit_set": "bore x1.1", "reason": "edit set 'bore x1.1' folds the surface over", "replaced_by": None}
    monkeypatch.setattr(pipeline, "augment", lambda mesh, **_: Augmentation(mesh, [], {}, None, [], [folded]))
    prepared = pipeline.prepare_object(pipeline.Source("hex_nut"), tmp_path, pipeline.Config(objects=["hex_nut"]))
    assert prepared.result.error == ("hex_nut: no edit set of the fastener preset makes a valid variant of this mesh "
                                     "(1 tried; the first: edit set 'bore x1.1' folds the surface over)")
    assert prepared.todo == []


def _x264_options(data: bytes) -> dict:
    """The settings x264 writes into the stream it encodes ("options: cabac=1 ref=1 ...")."""
    text = data[data.index(b"x264 - core"):].split(b"\0")[0].decode()
    return dict(item.split("=", 1) for item in text.split("options: ")[1].split())


def _reference_clip(size: int, **options) -> bytes:
    import av

    out = io.BytesIO()
    with av.open(out, "w", format="mp4") as clip:
        stream = clip.add_stream("h264", 20, options={"g": "2", "crf": "30", "threads": "1", **options})
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        for t in range(3):
            frame = av.VideoFrame.from_ndarray(np.full((size, size, 3), 40 * t, np.uint8), format="rgb24")
            frame.pts = t
            for packet in stream.encode(frame):
                clip.mux(packet)
        for packet in stream.encode():
            clip.mux(packet)
    return out.getvalue()


def test_the_cameras_videos_are_encoded_at_the_chosen_x264_preset(small_run):
    run, _, _ = small_run
    video = next((run / "dataset" / "videos" / IMAGE_KEY).rglob("*.mp4"))
    written = _x264_options(video.read_bytes())
    chosen, default = (_x264_options(_reference_clip(64, **p)) for p in ({"preset": lerobot_io.VIDEO_PRESET}, {}))
    analysis = ("ref", "subme", "me", "trellis", "rc_lookahead", "mixed_ref")
    assert {k: written[k] for k in analysis} == {k: chosen[k] for k in analysis} != {k: default[k] for k in analysis}
    assert written["keyint"] == "2" and written["threads"] == "1"  # lerobot's keyframes, slipdiff's one thread
