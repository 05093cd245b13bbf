"""benchmarks/gpu_call.sh: what a device call packs into its tarball, and RESTORE on a fresh machine.

Runs the script with bash on the CPU (nvidia-smi missing only leaves gpu.txt empty)."""

import os
import pathlib
import subprocess
import tarfile

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_call.sh"


def _gpu_call(tmp_path, res, *commands, restore=None):
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    env = {"PATH": "/usr/bin:/bin", "OUT": str(out), "RES": str(res)}
    if restore is not None:
        env["RESTORE"] = str(restore)
    proc = subprocess.run(["bash", str(SCRIPT), *commands], env=env, capture_output=True, text=True, timeout=60)
    return proc, out


def _members(tarball):
    with tarfile.open(tarball) as tar:
        return {m.name.removeprefix("./") for m in tar.getmembers() if m.isfile()}


def _write(path, text="x"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_tarball_leaves_out_full_checkpoints_and_finished_runs_portable_ones(tmp_path):
    res = tmp_path / "res"
    cmd = ("mkdir -p $RES/paper/cells/done/checkpoints/5 $RES/paper/cells/done/checkpoints_portable/5 "
           "$RES/paper/cells/cut/checkpoints/5 $RES/paper/cells/cut/checkpoints_portable/5 && "
           "echo {} > $RES/paper/cells/done/summary.json && "
           "for c in done cut; do for k in checkpoints checkpoints_portable; do "
           "echo w > $RES/paper/cells/$c/$k/5/state; done; echo m > $RES/paper/cells/$c/metrics.csv; done")
    proc, out = _gpu_call(tmp_path, res, "30", cmd)
    assert proc.returncode == 0, proc.stderr
    members = _members(out / "results.tar.gz")
    assert {"paper/cells/done/summary.json", "paper/cells/done/metrics.csv", "paper/cells/cut/metrics.csv",
            "paper/cells/cut/checkpoints_portable/5/state"} <= members
    assert not any("/checkpoints/" in m for m in members)
    assert "paper/cells/done/checkpoints_portable/5/state" not in members
    assert "=== rc=0" in (out / "log.txt").read_text()


def test_tarball_leaves_out_exported_runs_weights_and_tensorboard_files(tmp_path):
    res = tmp_path / "res"
    cmd = ("for c in done cut; do mkdir -p $RES/paper/cells/$c/tb; echo w > $RES/paper/cells/$c/params.msgpack; "
           "echo e > $RES/paper/cells/$c/tb/events; done; mkdir -p $RES/paper/cells/done/policy_export && "
           "echo p > $RES/paper/cells/done/policy_export/weights.npz && echo {} > $RES/paper/cells/done/summary.json")
    proc, out = _gpu_call(tmp_path, res, "30", cmd)
    assert proc.returncode == 0, proc.stderr
    members = _members(out / "results.tar.gz")
    assert {"paper/cells/done/policy_export/weights.npz", "paper/cells/cut/params.msgpack"} <= members
    assert "paper/cells/done/params.msgpack" not in members  # exported: its policy comes back
    assert not any("/tb/" in m for m in members)


def test_a_tarball_over_the_file_limit_comes_back_in_parts(tmp_path):
    res = tmp_path / "res"
    small = "echo a > $RES/a.txt"
    big = "head -c 17000000 /dev/urandom > $RES/big.bin"  # incompressible: > 16 MiB, the limit of one file
    proc, out = _gpu_call(tmp_path, res, "30", small, "30", big)
    assert proc.returncode == 0, proc.stderr
    parts = sorted(out.glob("results.tar.gz.part*"))
    assert len(parts) == 2 and not (out / "results.tar.gz").exists()  # the earlier whole one is gone
    assert all(p.stat().st_size <= 16 * 1024 * 1024 for p in parts)
    joined = tmp_path / "joined.tar.gz"
    joined.write_bytes(b"".join(p.read_bytes() for p in parts))
    assert {"a.txt", "big.bin"} <= _members(joined)
    assert "in 2 parts" in proc.stdout


def test_restore_unpacks_an_earlier_tarball_into_an_empty_results_folder(tmp_path):
    earlier = tmp_path / "earlier"
    _write(earlier / "paper" / "cells" / "cut" / "checkpoints_portable" / "5" / "state", "learner")
    restore = tmp_path / "prev.tar.gz"
    with tarfile.open(restore, "w:gz") as tar:
        tar.add(earlier, arcname=".")
    res = tmp_path / "res"  # a fresh machine: not there yet
    proc, out = _gpu_call(tmp_path, res, "30", "cat $RES/paper/cells/cut/checkpoints_portable/5/state > $RES/seen.txt",
                          restore=restore)
    assert proc.returncode == 0, proc.stderr
    assert (res / "seen.txt").read_text() == "learner"
    assert "unpacked RESTORE" in proc.stdout
    assert {"seen.txt", "paper/cells/cut/checkpoints_portable/5/state"} <= _members(out / "results.tar.gz")


def test_restore_leaves_a_warm_machines_results_as_they_are(tmp_path):
    earlier = tmp_path / "earlier"
    _write(earlier / "paper" / "cells" / "a" / "metrics.csv", "old")
    restore = tmp_path / "prev.tar.gz"
    with tarfile.open(restore, "w:gz") as tar:
        tar.add(earlier, arcname=".")
    res = tmp_path / "res"
    _write(res / "paper" / "cells" / "a" / "metrics.csv", "newer")
    proc, _ = _gpu_call(tmp_path, res, "30", "true", restore=restore)
    assert proc.returncode == 0, proc.stderr
    assert (res / "paper" / "cells" / "a" / "metrics.csv").read_text() == "newer"
    assert "not used" in proc.stdout


@pytest.mark.parametrize("make", ["missing", "corrupt", "truncated"])
def test_restore_of_a_missing_or_corrupt_tarball_stops_before_any_command(tmp_path, make):
    restore = tmp_path / "prev.tar.gz"
    if make == "corrupt":
        restore.write_bytes(b"not a tarball")
    elif make == "truncated":  # a call cut while copying: the first files unpack, then tar fails
        earlier = tmp_path / "earlier"
        _write(earlier / "a" / "small.txt")
        _write(earlier / "b" / "big.bin", os.urandom(1 << 20).hex())
        with tarfile.open(restore, "w:gz") as tar:
            tar.add(earlier / "a", arcname="a")
            tar.add(earlier / "b", arcname="b")
        restore.write_bytes(restore.read_bytes()[: restore.stat().st_size // 2])
    res = tmp_path / "res"
    proc, out = _gpu_call(tmp_path, res, "30", "touch $RES/ran", restore=restore)
    assert proc.returncode == 2
    assert "RESTORE" in proc.stderr
    assert not (res / "ran").exists() and not (out / "results.tar.gz").exists()
    assert not res.exists() or not any(res.iterdir())  # not left half unpacked
