"""Atomic, pickle-free persistence."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from riskrl._io import atomic_write_bytes, read_json, read_npz, write_json, write_npz, write_parquet


def test_json_round_trip_with_numpy(tmp_path):
    path = write_json(tmp_path / "a" / "x.json", {"a": np.float64(1.5), "b": np.arange(3), "c": np.int64(2)})
    assert read_json(path) == {"a": 1.5, "b": [0, 1, 2], "c": 2}


def test_npz_round_trip_and_refuses_objects(tmp_path):
    arrays = {"x": np.arange(6.0).reshape(2, 3), "y": np.array([1, 2], dtype=np.int32)}
    path = write_npz(tmp_path / "s.npz", arrays)
    back = read_npz(path)
    np.testing.assert_array_equal(back["x"], arrays["x"])
    assert back["y"].dtype == np.int32
    with pytest.raises(TypeError, match="pickle"):
        write_npz(tmp_path / "bad.npz", {"o": np.array([{"a": 1}], dtype=object)})
    assert not (tmp_path / "bad.npz").exists()


def test_read_npz_never_unpickles(tmp_path):
    path = tmp_path / "p.npz"
    np.savez(path, o=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="allow_pickle"):
        read_npz(path)


def test_atomic_write_leaves_no_temp_and_replaces(tmp_path):
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"old")
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_parquet(tmp_path):
    frame = pd.DataFrame({"a": [1, 2], "b": [0.5, 1.5]})
    path = write_parquet(tmp_path / "r.parquet", frame)
    pd.testing.assert_frame_equal(pd.read_parquet(path), frame)


def test_npz_keys_that_are_savez_arguments_and_object_fields(tmp_path):
    """np.savez took a key 'allow_pickle' as its own flag (the array vanished) and pickled a
    structured dtype with an object field; neither may happen."""
    import numpy as np

    from riskrl._io import read_npz, write_npz

    path = tmp_path / "a.npz"
    write_npz(path, {"allow_pickle": np.arange(3), "file": np.ones(2)})
    got = read_npz(path)
    assert sorted(got) == ["allow_pickle", "file"] and got["allow_pickle"].tolist() == [0, 1, 2]
    with pytest.raises(TypeError, match=r"holds Python objects and needs pickle"):
        write_npz(path, {"s": np.zeros(2, dtype=[("a", object)])})


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_atomic_write_gives_the_usual_file_mode(tmp_path, umask, mode):
    """The file gets 0o666 & ~umask like open() would, not the 0o600 of mkstemp's temp file."""
    import stat

    old = os.umask(umask)
    try:
        path = atomic_write_bytes(tmp_path / "f.bin", b"x")
        json_path = write_json(tmp_path / "d" / "f.json", {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode
    assert stat.S_IMODE(json_path.stat().st_mode) == mode
    assert os.umask(old) == old  # the umask is restored
