"""The on-disk cache: computed once per key, again for another key or a file it cannot read."""

import dataclasses

import torch

from slipdiff import cache, objects


def test_a_result_is_computed_once_per_key_and_again_when_its_file_is_unreadable(tmp_path, monkeypatch):
    monkeypatch.setenv("SLIPDIFF_CACHE", str(tmp_path))
    calls = []

    def compute(value):
        calls.append(value)
        return {"value": value, "tensor": torch.arange(3)}

    first = cache.cached("things", "a", b"key 1", lambda: compute(1))
    again = cache.cached("things", "a", b"key 1", lambda: compute(99))
    assert calls == [1] and again["value"] == 1 and torch.equal(again["tensor"], first["tensor"])
    assert cache.cached("things", "a", b"key 2", lambda: compute(2))["value"] == 2 and calls == [1, 2]
    files = sorted((tmp_path / "things").iterdir())
    assert [f.suffix for f in files] == [".pkl", ".pkl"]  # no temporary file left beside them
    for f in files:
        f.write_bytes(b"\x80\x04 cut short")
    assert cache.cached("things", "a", b"key 1", lambda: compute(3))["value"] == 3 and calls == [1, 2, 3]
    assert cache.cached("things", "a", b"key 1", lambda: compute(4))["value"] == 3  # written again
    assert cache.cached("things", "../a b/c", b"key", lambda: compute(5))["value"] == 5
    assert sorted(f.name.split("-")[0] for f in (tmp_path / "things").iterdir()) == [".._a_b_c", "a", "a"]


def test_a_builtin_object_is_made_once_and_read_back_the_same(tmp_path, monkeypatch):
    """What a new process reads from the cache is the object its generator makes, field by field."""
    monkeypatch.setenv("SLIPDIFF_CACHE", str(tmp_path))
    made = []
    build = objects._build
    monkeypatch.setattr(objects, "_build", lambda name: made.append(name) or build(name))
    objects._generate.cache_clear()  # as in a new process
    try:
        first = objects.load_builtin("hex_nut")
        objects._generate.cache_clear()
        second = objects.load_builtin("hex_nut")
    finally:
        objects._generate.cache_clear()
    assert made == ["hex_nut"]
    fresh = build("hex_nut")
    for field in dataclasses.fields(fresh):
        a, b = getattr(second, field.name), getattr(fresh, field.name)
        if isinstance(a, dict):
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), field.name
        elif torch.is_tensor(a):
            assert torch.equal(a, b), field.name
        else:
            assert a == b, field.name
    assert torch.equal(first.vertices, second.vertices)
