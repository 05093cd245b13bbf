"""op3mjx.run_io: the one atomic writer and JSON converter the train CLI, sweep, export and reports share."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from op3mjx import run_io


def test_write_json_converts_paths_numpy_and_non_finite(tmp_path):
    obj = {"out": Path("results") / "sweep", "x": np.float32(1.5), "n": np.int64(3), "ok": np.bool_(True),
           "bad": [math.nan, math.inf], "arr": np.arange(3), 7: (1, 2)}
    run_io.write_json(tmp_path / "a.json", obj)
    back = json.loads((tmp_path / "a.json").read_text())
    assert back == {"out": "results/sweep", "x": 1.5, "n": 3, "ok": True, "bad": [None, None],
                    "arr": [0, 1, 2], "7": [1, 2]}


def test_atomic_write_replaces_whole_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    run_io.atomic_write_bytes(path, b"old contents")
    run_io.atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"new"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.bin"]


def test_failed_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "f.json"
    run_io.write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        run_io.atomic_write_bytes(path, "not bytes")  # fails mid-write, after the temp file was opened
    assert run_io.read_json(path) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]
