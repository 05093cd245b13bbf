"""op3mjx.run_io: the one atomic writer and JSON converter the train CLI, sweep, export and reports share."""

import json
import math
import os
import subprocess
import sys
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


def test_stale_temp_files_of_killed_writers_are_removed_and_live_ones_kept(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # reaped: its pid is free
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "cells" / "c").mkdir(parents=True)
        stale = [tmp_path / f".summary.csv.tmp.{dead.pid}", tmp_path / "cells" / "c" / f".metrics.csv.tmp.{dead.pid}"]
        kept = [tmp_path / f".summary.md.tmp.{live.pid}",  # still being written by a running process
                tmp_path / "notes.tmp.1",  # not an atomic-write temp name (no leading dot)
                tmp_path / "summary.csv"]
        for p in stale + kept:
            p.write_text("x")
        assert sorted(run_io.remove_stale_tmp_files(tmp_path)) == sorted(stale)
        assert not any(p.exists() for p in stale) and all(p.exists() for p in kept)
        assert run_io.tmp_path_for(tmp_path / "a.png").name == f".a.png.tmp.{os.getpid()}"
    finally:
        live.kill()
        live.wait()
    assert not run_io.pid_alive(live.pid)
