import json
import zipfile

import numpy as np
import pytest

from slipdiff.atomic import write_npz
from slipdiff.errors import SlipdiffError
from slipdiff.packed import Packed, pack, read_arrays, unpacked, work_file, write_arrays
from slipdiff.pipeline import FORMAT, Source, generate


def _episode_like() -> dict:
    frames = np.zeros((20, 32, 32, 3), np.uint8)
    frames[:, 8:24, 8:24] = np.arange(20, dtype=np.uint8)[:, None, None, None]  # a rendered frame: flat areas
    return {"images_front": frames, "state": np.linspace(0, 1, 27).reshape(3, 9),
            "points": np.arange(12, dtype=np.float32).reshape(4, 3), "record": np.array('{"success": true}')}


def test_an_array_packed_ahead_is_written_as_the_file_would_pack_it(tmp_path):
    """A worker packs an episode's frames (`pack`); the driver writes them as they are: the same file."""
    arrays = _episode_like()
    frames = pack(arrays["images_front"])
    assert isinstance(frames, Packed) and len(frames.data) < arrays["images_front"].nbytes / 20
    assert np.array_equal(unpacked(frames), arrays["images_front"]) and unpacked(arrays["state"]) is arrays["state"]
    ahead = write_arrays(tmp_path / "ahead.arrays", **{**arrays, "images_front": frames})
    plain = write_arrays(tmp_path / "plain.arrays", **arrays)
    with zipfile.ZipFile(ahead) as a, zipfile.ZipFile(plain) as b:
        assert a.namelist() == b.namelist() and all(a.read(m) == b.read(m) for m in a.namelist())


def test_the_main_jobs_rollouts_come_back_with_their_frames_packed(tmp_path):
    from slipdiff.pipeline import Config, prepare_object, simulate
    from slipdiff.sim.validate import run_job

    prepared = prepare_object(Source("hex_nut"), tmp_path, Config([{"name": "hex_nut"}], variants=1, image_size=16))
    job = prepared.todo[1][2]
    (verdict, packed), (plain_verdict, plain) = simulate(job), run_job(job)
    assert verdict == plain_verdict and np.array_equal(packed.qpos, plain.qpos)
    assert packed.images.keys() == plain.images.keys() == {"front", "wrist"}
    for camera, frames in packed.images.items():
        assert isinstance(frames, Packed) and np.array_equal(frames.array(), plain.images[camera])


def test_packed_arrays_read_back_as_written_and_are_smaller_than_an_npz(tmp_path):
    arrays = _episode_like()
    packed, plain = write_arrays(tmp_path / "e.arrays", **arrays), write_npz(tmp_path / "e.npz", **arrays)
    with read_arrays(packed) as back:
        assert sorted(back.files) == sorted(arrays) and "state" in back and "job_q" not in back
        for name, value in arrays.items():
            assert back[name].dtype == value.dtype and back[name].shape == value.shape
            assert np.array_equal(back[name], value) and back[name].flags.writeable
        with pytest.raises(KeyError, match="job_q"):
            back["job_q"]
    assert packed.stat().st_size < plain.stat().st_size / 5
    with zipfile.ZipFile(packed) as archive:  # each member compressed by zstd, stored as it is
        assert {i.filename for i in archive.infolist()} == {f"{n}.npy.zst" for n in arrays}
        assert all(i.compress_type == zipfile.ZIP_STORED for i in archive.infolist())
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_a_file_that_is_not_packed_gets_an_error_that_says_what_to_do(tmp_path):
    bad = tmp_path / "variant_000.arrays"
    bad.write_bytes(b"half a file")
    with pytest.raises(SlipdiffError, match="variant_000.arrays is not a readable packed file.*remove it"):
        read_arrays(bad)
    damaged = write_arrays(tmp_path / "variant_001.arrays", **_episode_like())
    data = bytearray(damaged.read_bytes())
    data[200:210] = bytes(10)  # inside the first member's compressed bytes
    damaged.write_bytes(bytes(data))
    with read_arrays(damaged) as back, pytest.raises(SlipdiffError, match="images_front in .*variant_001.arrays is corrupt"):
        back["images_front"]


def test_work_files_are_named_by_object_and_variant(tmp_path):
    assert work_file(tmp_path, "mug") == tmp_path / "work" / "mug" / "canonical.arrays"
    assert work_file(tmp_path, "mug", 7) == tmp_path / "work" / "mug" / "variant_007.arrays"


def test_a_run_of_another_format_is_refused_by_name_not_resumed(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"objects": [{"name": "hex_nut"}], "format": FORMAT - 1}))
    with pytest.raises(SlipdiffError, match=f"another slipdiff version \\(run format {FORMAT - 1}; this one writes "
                                            f"format {FORMAT}\\), which it cannot resume; choose another --out"):
        generate([Source("hex_nut")], out, variants=1, progress=False)
