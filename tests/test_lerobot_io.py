"""Source demos as LeRobot datasets: written by lerobot, loaded by LeRobotDataset unchanged, read back."""

import json

import numpy as np
import pytest
import torch

from slipdiff import lerobot_fixes
from slipdiff.cli import main
from slipdiff.errors import SlipdiffError
from slipdiff.sim.criteria import CONTACT_TOLERANCE
from slipdiff.lerobot_io import (IMAGE_KEY, POINTS_KEY, WRIST_KEY, check_video_decoding, import_lerobot, load_demo, pose_to_vector,
                                save_demo, vector_to_pose, write_episodes)


def test_pose_vectors_round_trip():
    from slipdiff import se3

    T = se3.exp(torch.randn(5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))).numpy()
    assert np.abs(vector_to_pose(pose_to_vector(T)) - T).max() < 1e-12


def test_demo_dataset_loads_with_lerobot_and_round_trips(nut_demo, tmp_path):
    _, demo = nut_demo
    root = save_demo(demo, tmp_path / "nut")
    LeRobotDataset = import_lerobot()
    ds = LeRobotDataset("slipdiff/hex_nut_source", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == demo.steps and ds.fps == 20
    frame = ds[10]
    assert frame["observation.state"].shape == (9,) and frame["task"].startswith("pick up the hex nut")
    back = load_demo(root)
    assert np.abs(back.object_poses - demo.object_poses).max() < 1e-6
    assert np.abs(back.joints - demo.joints).max() < 1e-6
    assert np.array_equal(back.phase, demo.phase) and back.phases == demo.phases
    assert np.array_equal(back.contact_faces, demo.contact_faces)
    with pytest.raises(SlipdiffError, match="exists"):
        save_demo(demo, root)  # never overwritten
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_a_folder_that_is_not_a_demo_is_refused(tmp_path):
    (tmp_path / "meta").mkdir()
    with pytest.raises(SlipdiffError, match="not a slipdiff source demo"):
        load_demo(tmp_path)
    (tmp_path / "meta" / "slipdiff.json").write_text("{not json")
    with pytest.raises(SlipdiffError, match="unreadable LeRobot dataset"):
        load_demo(tmp_path)


def test_cli_demo_writes_a_dataset(tmp_path, capsys):
    assert main(["demo", "hex_nut", "--out", str(tmp_path / "ds")]) == 0
    out = capsys.readouterr().out
    assert "hex_nut" in out and "LeRobot dataset, 300 frames" in out
    assert (tmp_path / "ds" / "meta" / "info.json").is_file()
    assert main(["demo"]) == 2


def test_a_dataset_without_slipdiff_metadata_is_read_given_the_mesh(nut_demo, tmp_path):
    mesh, demo = nut_demo
    root = save_demo(demo, tmp_path / "teleop")
    (root / "meta" / "slipdiff.json").unlink()  # what a teleoperated Panda dataset would lack
    with pytest.raises(SlipdiffError, match="pass the object's mesh"):
        load_demo(root)
    inferred = load_demo(root, mesh=mesh)
    assert abs(inferred.phases.closed - demo.phases.closed) <= 6
    assert abs(inferred.phases.lowered - demo.phases.lowered) <= 6
    # the inferred contacts are where the pads' centres meet the mesh: on the same faces as the
    # recorded ones (along the closing axis within a millimetre), within the judge's contact tolerance
    # of them on the faces (the demo's grasp may sit higher on the part than its planned contacts)
    offset = inferred.contact_points - demo.contact_points
    axis = (demo.contact_points[1] - demo.contact_points[0]) / np.linalg.norm(demo.contact_points[1] - demo.contact_points[0])
    assert np.abs(offset @ axis).max() < 0.001 and np.linalg.norm(offset, axis=1).max() < CONTACT_TOLERANCE
    assert abs(inferred.width - demo.width) < 0.001
    assert inferred.figures["inferred"]
    from conftest import scaled
    from slipdiff.transfer import solve_joints, transfer

    out = transfer(inferred, mesh, *scaled(mesh, 1.1, 1.1, 1.0))
    assert bool(solve_joints(inferred, out).ok.all())


def test_a_video_that_cannot_be_decoded_is_a_one_line_error(tmp_path):
    broken = tmp_path / "episode_000000.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4)  # an MP4 header, then noise
    with pytest.raises(SlipdiffError, match="cannot decode episode_000000.mp4 .*--images png") as info:
        check_video_decoding(broken)
    assert "\n" not in str(info.value)


def _synthetic_episodes(count=2, frames=12, size=16, points=8):
    g = np.random.default_rng(0)
    return [{"state": g.normal(size=(frames, 9)), "action": g.normal(size=(frames, 9)),
             "object_pose": g.normal(size=(frames, 7)), "object_points": g.normal(size=(frames, points, 3)).astype(np.float32),
             "images": {c: g.integers(0, 255, (frames, size, size, 3), dtype=np.uint8) for c in ("front", "wrist")},
             "edit_set": json.dumps({"name": f"e{k}", "edits": []}), "success": True, "task": "pick it", "object": "o",
             "variant": k, "figures": {}} for k in range(count)]


@pytest.mark.parametrize("images", ["video", "png"])
def test_skipping_lerobots_empty_embedding_pass_writes_the_same_data(tmp_path, images):
    import pyarrow.parquet as pq
    from lerobot.datasets import lerobot_dataset

    episodes = _synthetic_episodes()
    options = dict(fps=20, image_size=16, repo_id="t/t", images=images)
    import_lerobot()
    patched = lerobot_dataset.embed_images
    assert patched.skips_tables_without_images
    write_episodes(tmp_path / "patched", episodes, **options)
    lerobot_dataset.embed_images = patched.original  # lerobot's own
    try:
        write_episodes(tmp_path / "lerobot", episodes, **options)
    finally:
        lerobot_dataset.embed_images = patched

    def table(root):
        (path,) = sorted((root / "data").rglob("*.parquet"))
        return pq.read_table(path).to_pydict()

    assert table(tmp_path / "patched") == table(tmp_path / "lerobot")


@pytest.mark.parametrize("images", ["video", "png"])
def test_frames_handed_straight_to_pyav_make_the_videos_lerobots_pil_images_make(tmp_path, monkeypatch, images):
    """The encoder thread's frames reach PyAV without a PIL image: the same MP4 bytes and statistics
    as through lerobot's own names (PIL's Image and PyAV's module), for streamed frames and PNGs."""
    import av
    from lerobot.datasets import video_utils
    from PIL import Image

    episodes = _synthetic_episodes(frames=30, size=32)
    options = dict(fps=20, image_size=32, repo_id="t/t", images=images)
    import_lerobot()
    assert video_utils.Image.passes_arrays and video_utils.Image.open is Image.open
    made = []

    class Counted(lerobot_fixes._ArrayFrame):
        def __init__(self, array):
            made.append(array.shape)
            super().__init__(array)

    monkeypatch.setattr(lerobot_fixes, "_ArrayFrame", Counted)
    write_episodes(tmp_path / "patched", episodes, **options)
    assert made == ([(32, 32, 3)] * 2 * 2 * 30 if images == "video" else [])  # every streamed frame, no PNG
    monkeypatch.setattr(video_utils, "Image", Image)
    monkeypatch.setattr(video_utils, "av", av)
    monkeypatch.setattr(lerobot_fixes, "_frames_straight_to_pyav", lambda: None)  # not put back by the writer
    write_episodes(tmp_path / "lerobot", episodes, **options)

    def files(root):
        root = root.resolve()
        return {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.suffix in (".mp4", ".png")}

    patched, lerobots = files(tmp_path / "patched"), files(tmp_path / "lerobot")
    assert patched.keys() == lerobots.keys() and (images == "png" or len(patched) == 2)
    assert all(patched[k] == lerobots[k] for k in patched)
    stats = [json.loads((tmp_path / run / "meta" / "stats.json").read_text()) for run in ("patched", "lerobot")]
    assert stats[0] == stats[1]


def test_image_statistics_by_value_counts_equal_lerobots_own_on_float_pixels():
    from lerobot.datasets import compute_stats

    import_lerobot()
    fixed = compute_stats.RunningQuantileStats
    assert fixed.exact_for_uint8
    lerobots = fixed.__mro__[1]
    frames = np.random.default_rng(1).integers(20, 200, (30, 12, 12, 3), dtype=np.uint8)
    frames[3, :2] = 255  # the range grows after the first frame, as a camera's does
    streamed = fixed()
    for frame in frames:  # lerobot's video encoder feeds one frame at a time
        streamed.update(frame.reshape(-1, 3))
    reference = lerobots()
    reference.update(frames.reshape(-1, 3).astype(np.float64))
    got, want = streamed.get_statistics(), reference.get_statistics()
    assert set(got) == set(want)
    for key in want:
        assert np.allclose(got[key], want[key], rtol=1e-12, atol=1e-9), key
    assert np.allclose(got["std"], frames.reshape(-1, 3).std(0), rtol=1e-12)
    int_batch = fixed()
    int_batch.update(np.array([[0], [200], [250]], dtype=np.int16))  # other integers: promoted, not squared in place
    assert np.isclose(int_batch.get_statistics()["std"][0], np.std([0, 200, 250]))


def test_value_counts_count_every_value_of_every_channel():
    rng = np.random.default_rng(2)
    frame = np.full((37, 29, 3), 90, np.uint8)  # mostly one value, as a camera's background; 1073 pixels, not a multiple of 4
    frame[5:20, 3:9] = rng.integers(0, 256, (15, 6, 3), dtype=np.uint8)
    frame[-1, -1] = [0, 255, 7]
    for flat in (frame.reshape(-1, 3), frame[:, ::2].reshape(-1, 3), frame.reshape(-1, 3)[:, ::2]):  # a copy, a column view
        want = np.stack([np.bincount(flat[:, c], minlength=256) for c in range(flat.shape[1])])
        got = lerobot_fixes._value_counts(flat)
        assert got.dtype == np.int64 and got.shape == want.shape and (got == want).all()


@pytest.mark.parametrize("images", ["video", "png"])
def test_a_datasets_camera_statistics_are_those_of_its_frames(tmp_path, images):
    episodes = _synthetic_episodes()  # 12 frames: lerobot's PNG path samples every one of them
    root = write_episodes(tmp_path / "ds", episodes, fps=20, image_size=16, repo_id="t/t", images=images)
    stats = json.loads((root / "meta" / "stats.json").read_text())[IMAGE_KEY]
    pixels = np.concatenate([ep["images"]["front"].reshape(-1, 3) for ep in episodes]) / 255.0
    assert np.allclose(np.ravel(stats["mean"]), pixels.mean(0), atol=1e-6)
    assert np.allclose(np.ravel(stats["std"]), pixels.std(0), atol=1e-6)  # lerobot 0.4.4 alone: about 0.0005


def test_videos_are_gathered_into_files_up_to_the_limit_and_every_frame_decodes_as_written(tmp_path, monkeypatch):
    """Each episode's video gets a file of its own while the dataset is written; `finish` joins them
    into files of at most VIDEO_FILE_MB a camera, and every frame decodes to what the episode's own
    file held (the same packets: equal, not merely close), at the right episode."""
    from torchcodec.decoders import VideoDecoder

    from slipdiff import lerobot_io

    LeRobotDataset = import_lerobot()
    options = dict(fps=20, image_size=128, repo_id="t/t")
    episodes = _synthetic_episodes(count=4, frames=40, size=128)  # noise: about 0.16 MB of video an episode
    monkeypatch.setattr(lerobot_io, "gather_videos", lambda root, file_mb: None)
    apart = write_episodes(tmp_path / "apart", episodes, **options)
    monkeypatch.undo()
    one_file = write_episodes(tmp_path / "default", episodes, **options)
    monkeypatch.setattr(lerobot_io, "VIDEO_FILE_MB", 0.4)
    gathered = write_episodes(tmp_path / "gathered", episodes, **options)
    count = {root: {key: sorted((root / "videos" / key).rglob("*.mp4")) for key in (IMAGE_KEY, WRIST_KEY)}
             for root in (apart, one_file, gathered)}
    assert [len(v) for v in count[apart].values()] == [4, 4]  # a file an episode while writing
    assert [len(v) for v in count[one_file].values()] == [1, 1]
    assert all(1 < len(v) < 4 for v in count[gathered].values())  # two or three episodes a file
    assert json.loads((one_file / "meta" / "info.json").read_text())["video_files_size_in_mb"] == 200  # lerobot's own
    assert not [p for p in gathered.rglob(".*")]  # nothing of the gathering left behind
    for root in (one_file, gathered):
        for key, videos in count[root].items():
            assert sum(VideoDecoder(str(v)).metadata.num_frames for v in videos) == 160
            assert all(v.stat().st_mode & 0o777 == 0o644 for v in videos)
    reference = LeRobotDataset("t/t", root=apart)
    for root in (one_file, gathered):
        ds = LeRobotDataset("t/t", root=root)
        for t in range(0, 160, 3):
            for key in (IMAGE_KEY, WRIST_KEY):
                assert torch.equal(ds[t][key], reference[t][key]), (root.name, t, key)
    last = ds[159][IMAGE_KEY].permute(1, 2, 0).numpy()
    source = episodes[3]["images"]["front"][39].astype(np.float32) / 255
    assert np.abs(last - source).mean() < np.abs(last - episodes[2]["images"]["front"][39] / 255).mean()


def test_saving_without_per_frame_task_lookups_or_table_hashing_writes_the_same_data(tmp_path, monkeypatch):
    """lerobot's episode saving with its task indices remembered, its episode tables unhashed and their
    array columns made Arrow arrays whole writes what lerobot's own writes, tasks included (three
    episodes of two tasks), in the same parquet schema; a table made outside the saving still gets
    datasets' fingerprint of its contents."""
    import datasets
    import pyarrow.parquet as pq
    from datasets import arrow_dataset, fingerprint
    from lerobot.datasets import lerobot_dataset

    import_lerobot()
    metadata, dataset = lerobot_dataset.LeRobotDatasetMetadata, lerobot_dataset.LeRobotDataset
    assert metadata.get_task_index.remembered and dataset._save_episode_data.unhashed
    episodes = _synthetic_episodes(count=3)
    for ep, task in zip(episodes, ("pick the nut", "pick the gear", "pick the nut")):
        ep["task"] = task
    randoms, random_fingerprint = [], fingerprint.generate_random_fingerprint
    monkeypatch.setattr(fingerprint, "generate_random_fingerprint", lambda *a: randoms.append(1) or random_fingerprint(*a))
    options = dict(fps=20, image_size=16, repo_id="t/t")
    fixed = write_episodes(tmp_path / "fixed", episodes, **options)
    assert len(randoms) >= 3  # each saved episode's table
    table = {"a": [1, 2, 3]}
    assert datasets.Dataset.from_dict(table)._fingerprint == datasets.Dataset.from_dict(table)._fingerprint
    monkeypatch.setattr(metadata, "get_task_index", metadata.get_task_index.original)
    monkeypatch.setattr(dataset, "_save_episode_data", dataset._save_episode_data.original)
    monkeypatch.setattr(arrow_dataset, "generate_fingerprint", arrow_dataset.generate_fingerprint.original)
    monkeypatch.setattr(lerobot_fixes, "apply", lambda: None)  # the writer would put them back
    own = write_episodes(tmp_path / "own", episodes, **options)
    assert not hasattr(dataset._save_episode_data, "unhashed")

    def table(root):
        (path,) = sorted((root / "data").rglob("*.parquet"))
        return pq.read_table(path)

    assert table(fixed).to_pydict() == table(own).to_pydict() and table(fixed).schema == table(own).schema
    assert "extension<" in str(table(fixed).schema.field(POINTS_KEY).type)  # an Array2D column among them
    assert sorted(set(table(fixed).to_pydict()["task_index"])) == [0, 1]
    frames = import_lerobot()("t/t", root=fixed)
    assert [frames[i]["task"] for i in (0, 12, 24)] == ["pick the nut", "pick the gear", "pick the nut"]


def test_video_episodes_saved_whole_write_what_lerobots_add_frame_writes(tmp_path, monkeypatch):
    """A video dataset whose episodes go to lerobot's `save_episode` whole, the frames straight to its
    streaming encoder, has the same tables, statistics, metadata and MP4 bytes as one written frame by
    frame through `add_frame` (two episodes of two tasks, both cameras), and loads the same."""
    import pyarrow.parquet as pq

    from slipdiff import lerobot_io

    episodes = _synthetic_episodes(count=2, frames=30, size=32)
    episodes[1]["task"], episodes[1]["success"] = "place it", False
    options = dict(fps=20, image_size=32, repo_id="t/t", images="video")
    saved_whole = []
    streamed = lerobot_io._save_streamed
    monkeypatch.setattr(lerobot_io, "_save_streamed", lambda *args: saved_whole.append(1) or streamed(*args))
    whole = write_episodes(tmp_path / "whole", episodes, **options).resolve()
    assert len(saved_whole) == 2
    monkeypatch.setattr(lerobot_io, "_save_streamed", lerobot_io._save_frame_by_frame)
    by_frame = write_episodes(tmp_path / "by_frame", episodes, **options).resolve()
    files = [sorted(p for p in root.rglob("*") if p.suffix in (".mp4", ".parquet", ".json")) for root in (whole, by_frame)]
    assert [p.relative_to(whole) for p in files[0]] == [p.relative_to(by_frame) for p in files[1]]
    assert {p.suffix for p in files[0]} == {".mp4", ".parquet", ".json"}
    for a, b in zip(*files):
        assert pq.read_table(a).equals(pq.read_table(b)) if a.suffix == ".parquet" else a.read_bytes() == b.read_bytes(), a.name
    ds = [import_lerobot()("t/t", root=root) for root in (whole, by_frame)]
    for t in (0, 29, 30, 59):
        assert all(torch.equal(ds[0][t][k], ds[1][t][k]) for k in ds[0][t] if isinstance(ds[0][t][k], torch.Tensor))
        assert ds[0][t]["task"] == ds[1][t]["task"]
