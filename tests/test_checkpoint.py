"""Crash-safe writes (hqp_jax.checkpoint): atomic replace, pytree round trip, clear errors."""

import numpy as np
import pytest

from hqp_jax import checkpoint


def test_write_text_replaces_atomically(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    checkpoint.write_text(p, "one")
    checkpoint.write_text(p, "two")
    assert p.read_text() == "two"
    assert [q.name for q in p.parent.iterdir()] == ["a.txt"]  # no temp file left behind


def test_failed_write_leaves_old_file(tmp_path, monkeypatch):
    p = tmp_path / "a.bin"
    checkpoint.write_bytes(p, b"old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.os, "replace", boom)
    with pytest.raises(OSError):
        checkpoint.write_bytes(p, b"new")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["a.bin"]


def test_tree_round_trip_and_shape_check(tmp_path):
    tree = {"w": np.arange(6.0).reshape(2, 3), "b": (np.float32(1.5), np.array([1, 2]))}
    checkpoint.save_tree(tmp_path / "t.npz", tree, meta={"step": 7})
    back, meta = checkpoint.load_tree(tmp_path / "t.npz", tree)
    assert meta == {"step": 7}
    np.testing.assert_array_equal(back["w"], tree["w"])
    assert back["b"][0].dtype == np.float32 and back["b"][0] == 1.5
    with pytest.raises(ValueError, match="shape"):
        checkpoint.load_tree(tmp_path / "t.npz", {"w": np.zeros(6), "b": tree["b"]})
    with pytest.raises(ValueError, match="leaves"):
        checkpoint.load_tree(tmp_path / "t.npz", {"w": tree["w"]})


def test_pin_config_stores_once_and_reports_a_different_definition(tmp_path):
    p = tmp_path / "config.json"
    assert checkpoint.pin_config(p, {"n": 3, "seed": 0}) is None
    assert checkpoint.pin_config(p, {"n": 3, "seed": 0}) is None
    assert checkpoint.pin_config(p, {"n": 4, "seed": 0}) == {"n": 3, "seed": 0}
    assert checkpoint.pin_config(p, {"n": 3, "seed": 0}) is None  # the stored one is kept
