"""The shared file helpers: one atomic write, one JSON writer on top of it, one reader of format-checked JSON."""

import json

import numpy as np
import pytest

from worldpilot.fileio import atomic_write, read_format_json, write_json


class ManifestError(Exception):
    pass


def test_atomic_write_replaces_whole_files_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "arr.npy"
    atomic_write(path, lambda tmp: np.save(tmp, np.arange(3)))  # numpy keeps a name that ends in .npy
    np.testing.assert_array_equal(np.load(path), np.arange(3))

    def half(tmp):
        tmp.write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half)
    np.testing.assert_array_equal(np.load(path), np.arange(3))  # the old file is intact
    assert sorted(p.name for p in path.parent.iterdir()) == ["arr.npy"]


def test_write_json_then_read_format_json(tmp_path):
    path = tmp_path / "m.json"
    write_json(path, {"format": "f", "version": 2, "a": 1}, indent=4)
    assert path.read_text().endswith("}\n") and '\n    "a": 1' in path.read_text()
    assert read_format_json(path, "f", ManifestError, version=2, required=("a",))["a"] == 1
    with pytest.raises(ManifestError, match=r"nowhere\.json: missing \(make it\)"):
        read_format_json(tmp_path / "nowhere.json", "f", ManifestError, "make it")
    with pytest.raises(ManifestError, match="format 'f', expected 'g'"):
        read_format_json(path, "g", ManifestError)
    with pytest.raises(ManifestError, match="version 2, expected 3"):
        read_format_json(path, "f", ManifestError, version=3)
    with pytest.raises(ManifestError, match="missing fields 'b', 'c'"):
        read_format_json(path, "f", ManifestError, required=("a", "b", "c"))
    path.write_text(json.dumps([1, 2]))
    with pytest.raises(ManifestError, match="format 'list'"):
        read_format_json(path, "f", ManifestError)
    path.write_text("{trunc")
    with pytest.raises(ManifestError, match="not valid JSON"):
        read_format_json(path, "f", ManifestError)
