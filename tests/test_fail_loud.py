"""Fail loud, never overwrite (issue 65): NaN / infinite settings and flags are refused before anything is
built, training stops at a non-finite update and writes no summary, export never replaces a folder silently
and lands whole or not at all, evaluate checks its video path before any episode, and a resume falls back
past an unreadable newest checkpoint (and repairs a metrics.csv cut mid-row).

The input tests call each CLI's `main` in-process with the env constructor, every trainer and every
evaluation replaced by functions that fail the test, so nothing is compiled. The training tests run the
tiny OP3 setup of tests/test_train_cli.py (4 envs, 8 updates of 8 env steps) in-process.
"""

import dataclasses
import json
import logging
import re
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks

from experiments import robustness as robustness_cli
from op3mjx import env as env_lib
from op3mjx import deploy, evaluate, export, gait, networks, robustness, run_dir, run_io, scene, train, video, walk
from op3mjx.algos import checkpoint, loop
from op3mjx.randomize import RandomizationConfig
from op3mjx.run_config import RunConfig, validate
from op3mjx.typed_config import RunConfigError, field_keys, type_name

NUM_ENVS, UNROLL, UPDATES = 4, 2, 8
PER_UPDATE = NUM_ENVS * UNROLL
TIMESTEPS = UPDATES * PER_UPDATE
TINY = ["--algo", "ppo", "--preprocess", "raw", "--terrain", "flat", "--num-envs", str(NUM_ENVS),
        "--timesteps", str(TIMESTEPS), "--seed", "0", "--episode-steps", "5", "--eval-episodes", "2",
        "--set", f"unroll_length={UNROLL}", "--set", "net.value_hidden_layer_sizes=32,32", "--no-progress"]
NONFINITE = ("nan", "inf", "-inf")


def _forbidden(*args, **kwargs):
    raise AssertionError("something was built, trained or evaluated before the bad input was rejected")


@pytest.fixture
def nothing_runs(monkeypatch):
    """The env constructor, every trainer, both evaluation backends and the native walk fail the test."""
    monkeypatch.setattr(env_lib.OP3Env, "__init__", _forbidden)
    for name, entry in list(train.ALGORITHMS.items()):
        monkeypatch.setitem(train.ALGORITHMS, name, entry._replace(train=_forbidden))
    for name in ("evaluate_mujoco", "evaluate_mjx"):
        monkeypatch.setattr(evaluate, name, _forbidden)
    monkeypatch.setattr(walk, "walk", _forbidden)
    monkeypatch.setattr(robustness, "run", _forbidden)


def _run_main(main, args, capsys) -> tuple[int, str]:
    t0 = time.time()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err
    assert time.time() - t0 < 30, "rejecting bad input took too long"
    return rc, err


# ------------------------------------------------------------------------ every --set key ---

def _float_keys(listing: str) -> list[tuple[str, str]]:
    """(key, type) of the float-typed keys in `--list-keys` output (lines 'KEY TYPE default VALUE')."""
    out = []
    for line in listing.splitlines():
        m = re.match(r"^  (\S+)\s+(.+?)\s+default ", line)
        if m and re.search(r"\bfloat\b", m.group(2)):
            out.append((m.group(1), m.group(2)))
    return out


def _set_key_cases() -> list[tuple[list[str], str, str]]:
    """([extra args], key, type): every float --set key that `--list-keys` shows for each algorithm (env and
    network keys once, with ppo; fuzzy_b's preprocessing keys), plus the randomisation ranges."""
    cases, seen = [], set()
    for algo in train.ALGORITHMS:
        for preprocess in ("raw", "fuzzy_b"):
            for key, hint in _float_keys(train._list_keys(algo, preprocess)):
                shared = not key.startswith(("env.", "net."))
                if (algo if shared else "", key) in seen:
                    continue
                seen.add((algo if shared else "", key))
                cases.append((["--algo", algo, "--preprocess", preprocess], key, hint))
    for key, hint, _ in field_keys(RandomizationConfig, "env.randomization."):
        cases.append((["--randomize"], key, type_name(hint) or str(hint)))
    return cases


def _bad_value(hint: str, bad: str) -> str:
    """A value of type `hint` with `bad` in it: a pair for a fixed (float, float) tuple, else `bad`."""
    return f"{bad},1.0" if re.search(r"tuple\[float, float\]", hint) else bad


SET_CASES = _set_key_cases()


def test_the_listing_covers_every_kind_of_float_setting():
    keys = {key for _, key, _ in SET_CASES}
    for expected in ("learning_rate", "entropy_cost", "anchor_kl_cost", "max_kl", "rms_decay", "env.fall_tilt_deg",
                     "env.reward.forward", "env.sim.timestep", "env.preprocess_params.centers",
                     "env.randomization.kp_scale", "env.randomization.imu_noise_std", "max_grad_norm"):
        assert expected in keys, expected
    assert len(SET_CASES) > 40


@pytest.mark.parametrize("bad", NONFINITE)
@pytest.mark.parametrize("extra,key,hint", SET_CASES, ids=[f"{'/'.join(e[1::2]) or 'randomize'}:{k}"
                                                           for e, k, _ in SET_CASES])
def test_nonfinite_set_value_is_rejected_before_anything_is_built(extra, key, hint, bad, tmp_path, capsys,
                                                                  nothing_runs):
    out = tmp_path / "run"
    rc, err = _run_main(train.main, [*TINY, *extra, "--out", out, "--set", f"{key}={_bad_value(hint, bad)}"], capsys)
    assert rc == 2, err
    assert "finite" in err and key.split(".")[-1] in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists()


def test_api_values_are_checked_like_command_line_strings(tmp_path, nothing_runs):
    base = RunConfig(algo="ppo", preprocess="raw", terrain="flat", num_envs=4, timesteps=8, seed=0,
                     out_dir=str(tmp_path / "x"))
    for field, value in (("algo_overrides", (("learning_rate", float("nan")),)),
                         ("env_overrides", (("reward.forward", float("inf")),)),
                         ("env_overrides", (("sim.timestep", np.float32("-inf")),))):
        with pytest.raises(RunConfigError, match="finite"):
            validate(dataclasses.replace(base, **{field: value}))


# ------------------------------------------------------------------------ every float flag ---

FLAT_RAW = env_lib.EnvConfig(terrain="flat", preprocess="raw")


def _params(hidden=(8, 8), scale=1.0):
    """(normalizer, policy, None) params of a randomly initialised policy MLP for FLAT_RAW, times `scale`."""
    obs_size = env_lib.observation_size(FLAT_RAW)
    nets = ppo_networks.make_ppo_networks(obs_size, len(gait.POLICY_PARAM_NAMES), policy_hidden_layer_sizes=hidden,
                                          preprocess_observations_fn=running_statistics.normalize)
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.float32))
    policy = jax.tree_util.tree_map(lambda x: x * scale, nets.policy_network.init(jax.random.PRNGKey(len(hidden))))
    return norm, policy, None


def _policy_dir(tmp_path: Path) -> Path:
    """An exported (8, 8) policy for FLAT_RAW, written without any compile."""
    return export.export_policy(_params(), FLAT_RAW, tmp_path / "policy", onnx=False)


@pytest.fixture
def policy_dir(tmp_path):
    return _policy_dir(tmp_path)


def _flag_cases():
    """(name, main, args before the bad value, flag, how the bad value is written)."""
    return [
        ("train --time-budget", train.main, lambda p, t: [*TINY, "--out", t / "run"], "--time-budget", "{}"),
        ("train --init-std", train.main, lambda p, t: [*TINY, "--out", t / "run"], "--init-std", "{}"),
        ("train --start-at-action", train.main, lambda p, t: [*TINY, "--out", t / "run"], "--start-at-action",
         "0,{},0,0,0,0"),
        ("walk --seconds", walk.main, lambda p, t: [], "--seconds", "{}"),
        ("walk --step-length", walk.main, lambda p, t: [], "--step-length", "{}"),
        ("walk --start-x", walk.main, lambda p, t: [], "--start-x", "{}"),
        ("evaluate --randomize", evaluate.main, lambda p, t: [p, "--randomize"], None, "imu_noise_std={}"),
        ("evaluate --randomize range", evaluate.main, lambda p, t: [p, "--randomize"], None, "kp_scale=0.9,{}"),
        ("robustness --scales", robustness_cli.main, lambda p, t: [p, "--out", t / "rep", "--jax-cache", ""],
         "--scales", "0.5,{}"),
        ("robustness --randomize", robustness_cli.main, lambda p, t: [p, "--out", t / "rep", "--jax-cache", "",
                                                                       "--randomize"], None, "friction={},1"),
    ]


FLAG_CASES = _flag_cases()


@pytest.mark.parametrize("bad", NONFINITE)
@pytest.mark.parametrize("name,main,before,flag,form", FLAG_CASES, ids=[c[0] for c in FLAG_CASES])
def test_nonfinite_flag_value_is_a_one_line_error_before_any_work(name, main, before, flag, form, bad, tmp_path,
                                                                  capsys, nothing_runs):
    policy = _policy_dir(tmp_path)
    value = form.format(bad)
    args = [*before(policy, tmp_path), *([f"{flag}={value}"] if flag else [value])]
    rc, err = _run_main(main, args, capsys)
    assert rc == 2, err
    assert "finite" in err and "Traceback" not in err, err
    assert [line for line in err.splitlines() if "error" in line.lower()] and \
        len([line for line in err.splitlines() if "error" in line.lower()]) == 1, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "rep").exists()


def test_robustness_scales_must_be_height_factors(policy_dir, tmp_path, capsys, nothing_runs):
    rc, err = _run_main(robustness_cli.main, [policy_dir, "--out", tmp_path / "rep", "--jax-cache", "",
                                              "--scales=0.5,-1"], capsys)
    assert rc == 2 and "--scales must be >= 0" in err, err


# ------------------------------------------------------------------------ walk ---

@pytest.mark.parametrize("start_x", ["1000", "-5", "0.3"])
def test_walk_refuses_a_start_off_the_course(start_x, capsys, nothing_runs):
    rc, err = _run_main(walk.main, ["--terrain", "paper", f"--start-x={start_x}"], capsys)
    assert rc == 2 and "off the course" in err and "Traceback" not in err, err


def test_walk_start_range_is_the_start_floor():
    paper, flat = scene.get_terrain("paper"), scene.get_terrain("flat")
    walk.check_start_x(paper, 0.0)
    walk.check_start_x(paper, -0.2)
    walk.check_start_x(flat, 1.0)  # no platforms: up to the finish line
    for terrain, x in ((paper, paper.platform_edges[0]), (flat, flat.finish_x), (paper, -paper.gap - 0.01)):
        with pytest.raises(ValueError, match="off the course"):
            walk.check_start_x(terrain, x)


def test_walk_video_path_is_checked_before_walking(tmp_path, capsys, nothing_runs):
    (tmp_path / "file").write_text("x")
    rc, err = _run_main(walk.main, ["--video", tmp_path / "file" / "walk.mp4"], capsys)
    assert rc == 2 and "is a file, not a folder" in err, err


# ------------------------------------------------------------------------ export ---

def test_export_refuses_a_non_empty_folder_unless_overwrite(policy_dir, tmp_path):
    params, config = _params((16, 16)), FLAT_RAW
    before = {p.name: p.read_bytes() for p in policy_dir.iterdir()}
    with pytest.raises(ValueError, match="already holds an exported policy.*--overwrite"):
        export.export_policy(params, config, policy_dir, onnx=False)
    assert {p.name: p.read_bytes() for p in policy_dir.iterdir()} == before  # untouched
    export.export_policy(params, config, policy_dir, onnx=False, overwrite=True)
    assert deploy.Policy.load(policy_dir).layers[0][0].shape[1] == 16  # the new (16, 16) network replaced it
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    for overwrite in (False, True):  # a folder that is not an export is never replaced
        with pytest.raises(ValueError, match="is not an op3mjx policy export"):
            export.export_policy(params, config, other, onnx=False, overwrite=overwrite)
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    export.export_policy(params, config, empty, onnx=False)  # an empty folder is fine
    assert (empty / deploy.POLICY_FILE).is_file()


def test_export_is_atomic_under_a_crash(policy_dir, tmp_path, monkeypatch):
    config = FLAT_RAW
    real_write_json = run_io.write_json

    def crash(path, obj):  # weights.npz is written by then: the crash comes mid-export
        assert (Path(path).parent / deploy.WEIGHTS_FILE).is_file()
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(run_io, "write_json", crash)
    fresh = tmp_path / "deep" / "new_policy"
    with pytest.raises(OSError, match="simulated"):
        export.export_policy(_params((16, 16)), config, fresh, onnx=False)
    assert not (tmp_path / "deep").exists()  # nothing left, not even the parent made for it
    before = {p.name: p.read_bytes() for p in policy_dir.iterdir()}
    with pytest.raises(OSError, match="simulated"):
        export.export_policy(_params((16, 16)), config, policy_dir, onnx=False, overwrite=True)
    assert {p.name: p.read_bytes() for p in policy_dir.iterdir()} == before  # the old export intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]  # no temporary folder left
    monkeypatch.setattr(run_io, "write_json", real_write_json)
    with pytest.raises(ValueError, match="NaN or infinite"):  # a diverged run's params: nothing at all
        export.export_policy(_params(scale=float("nan")), config, fresh, onnx=False)
    assert not (tmp_path / "deep").exists()


def test_export_cli_out_is_a_file_or_a_full_folder(policy_dir, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    for out, message in ((tmp_path / "file", "is a file, not a folder"), (policy_dir, "--overwrite")):
        rc, err = _run_main(export.main, [tmp_path / "no_run", "--out", out, "--no-onnx"], capsys)
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "file").read_text() == "x"


# ------------------------------------------------------------------------ evaluate ---

def test_evaluate_video_to_an_unwritable_path_fails_before_any_episode(policy_dir, tmp_path, capsys, nothing_runs):
    (tmp_path / "file").write_text("x")
    for path, message in ((tmp_path / "file" / "v.mp4", "is a file, not a folder"), (tmp_path, "must end in"),
                          (tmp_path / "v.txt", "must end in")):
        rc, err = _run_main(evaluate.main, [policy_dir, "--steps", "1", "--video", path], capsys)
        assert rc == 2 and message in err and "Traceback" not in err, err


class _FailingRecorder:
    """A video.Recorder whose file cannot be written (frames are not rendered)."""

    def __init__(self, fps):
        self.overlay = None

    def callback(self, model, data, step):
        pass

    def save(self, path):
        raise OSError(f"cannot write {path} (simulated)")


def test_evaluate_prints_results_before_the_video_and_flags_nonfinite_actions(policy_dir, tmp_path, capsys,
                                                                             monkeypatch):
    monkeypatch.setattr(video, "Recorder", _FailingRecorder)
    monkeypatch.setattr(deploy.Policy, "action", lambda self, obs: np.full(self.action_size, np.nan))
    rc = evaluate.main([str(policy_dir), "--episodes", "2", "--steps", "3", "--json", "--video",
                        str(tmp_path / "v.mp4")])
    captured = capsys.readouterr()
    assert rc == 2 and "the video" in captured.err and "simulated" in captured.err, captured.err
    out = json.loads(captured.out.strip().splitlines()[-1])  # the results came first
    assert out["per_episode"]["nonfinite_action"] == [True, True]
    assert out["mean_nonfinite_action"] == 1.0 and out["success_rate"] == 0.0
    assert out["per_episode"]["length_steps"] == [0, 0]  # ended at the first action: never a walk
    assert "NaN or infinite in 2 of 2 episodes" in captured.err


# ------------------------------------------------------------------------ metrics.csv ---

def test_a_row_cut_mid_way_is_repaired_and_said(tmp_path):
    path = tmp_path / "m.csv"
    run_io.write_csv(path, ["a", "b", "c"], [{"a": 1, "b": 2.5, "c": 3}, {"a": 4, "b": 5.125, "c": 6.75}])
    text = path.read_text()
    path.write_text(text[:-3])  # '6.' of '6.75' left: that cell cannot be trusted
    rows, repairs = run_io.read_csv_checked(path)
    assert rows == [{"a": "1", "b": "2.5", "c": "3"}, {"a": "4", "b": "5.125", "c": ""}]
    assert repairs == [(1, "line 3 was cut after 2 of 3 cells: c left empty")]
    path.write_text(text + "7,8,9,10\n")
    rows, repairs = run_io.read_csv_checked(path)
    assert len(rows) == 2 and repairs == [(None, "line 4 has 4 cells for 3 columns: dropped")]
    assert run_io.read_csv_checked(tmp_path / "m.csv")[0] == rows


# ------------------------------------------------------------------------ checkpoints ---

def test_a_failed_read_raises_one_error_without_the_noise_of_its_sibling_tasks(tmp_path, caplog, monkeypatch):
    """What orbax does when one of its concurrent reads fails (issue 65): the sibling asyncio tasks' failures
    are logged with tracebacks, and an un-retrieved future reaches sys.unraisablehook, before the error."""
    c = checkpoint.Checkpointer(tmp_path / "c")
    asyncio_level = logging.getLogger("asyncio").level
    c.save(1, {"w": np.zeros(3, np.float32)}, {"algorithm": "ppo"})
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)

    def noisy_restore(*args, **kwargs):
        for _ in range(3):
            logging.getLogger("asyncio").error("Task exception was never retrieved", exc_info=ValueError("DATA_LOSS"))
            sys.unraisablehook(type("Unraisable", (), {"exc_value": ValueError("DATA_LOSS")})())
        raise ValueError("DATA_LOSS: Error reading local file [tensorstore_spec='{...}']")

    monkeypatch.setattr(c._manager, "restore", noisy_restore)
    with caplog.at_level(logging.DEBUG):
        with pytest.raises(checkpoint.CheckpointError, match=r"unreadable \(metadata\): ValueError: DATA_LOSS: "
                                                             r"Error reading local file$"):
            c.read_meta(1)
    assert not caplog.records and not unraisable
    assert logging.getLogger("asyncio").level == asyncio_level and sys.unraisablehook == unraisable.append


# ------------------------------------------------------------------------ training runs ---

@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    """The tiny run, uninterrupted (checkpoints at updates 6, 7, 8 and the portable one at 8)."""
    out = tmp_path_factory.mktemp("fail_loud") / "straight"
    assert train.main([*TINY, "--out", str(out)]) == 0
    return out


def test_nonfinite_loss_stops_training_keeps_the_last_checkpoint_and_writes_no_summary(tmp_path, capsys,
                                                                                        monkeypatch):
    """The PPO update's loss and params turn NaN from update 4 on (the normaliser has then seen 4 x 8
    observations): the run must stop there with exit code 1."""
    spec = loop.ALGORITHM_SPECS["ppo"]

    def diverging_update(config, nets, params, opt_state, normalizer_params, data, key, axis):
        params, opt_state, metrics = spec.update(config, nets, params, opt_state, normalizer_params, data, key, axis)
        count = getattr(normalizer_params.count, "lo", normalizer_params.count)  # brax's UInt64 (hi, lo) or a number
        poison = jnp.where(count > 3 * PER_UPDATE, jnp.nan, 1.0)
        params = jax.tree_util.tree_map(lambda p: p * poison, params)
        return params, opt_state, dict(metrics, total_loss=metrics["total_loss"] * poison)

    monkeypatch.setitem(loop.ALGORITHM_SPECS, "ppo", spec._replace(update=diverging_update))
    out = tmp_path / "nan"
    rc = train.main([*TINY, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "training diverged in update 4 (of 8)" in err and "total_loss" in err and "policy params" in err, err
    assert "the last checkpoint, update 3, is kept" in err, err
    assert run_dir.checkpoint_steps(out / "checkpoints") == [1, 2, 3]
    for name in ("summary.json", "params.msgpack", "policy.json", "eval_record.npz"):
        assert not (out / name).exists(), name
    assert [int(r["env_steps"]) for r in run_io.read_csv(out / "metrics.csv")] == [8, 16, 24]  # no NaN report


def test_resume_falls_back_past_a_truncated_newest_checkpoint_and_continues_exactly(straight_run, tmp_path, capsys):
    out = tmp_path / "killed"
    shutil.copytree(straight_run, out)
    for name in ("summary.json", "params.msgpack", "policy.json", "policy_check.npz", "eval_record.npz"):
        (out / name).unlink()  # as if killed after its last checkpoint
    for sub in ("checkpoints", "checkpoints_portable"):  # update 8 truncated, in both forms
        for f in (out / sub / "8" / "state").rglob("*"):
            if f.is_file() and f.name not in ("_METADATA", "commit_success.txt"):
                with open(f, "r+b") as fh:
                    fh.truncate(3)
    metrics = (out / "metrics.csv").read_text()
    (out / "metrics.csv").write_text(metrics[:-20])  # the last row (update 8) cut mid-row
    capsys.readouterr()

    assert train.main([*TINY, "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "unreadable checkpoint(s) skipped" in err and f"{out}/checkpoints/8 " in err, err
    assert f"Resuming from {out}/checkpoints/7 (update 7) instead: the work of update 8 is lost" in err, err
    assert "metrics.csv was damaged: line 9 was cut" in err and "logs that update again" in err, err
    assert "Traceback" not in err, err
    assert (out / "checkpoints" / "8.unreadable").is_dir() and run_dir.checkpoint_steps(out / "checkpoints")[-1] == 8
    a, b = networks.load_run(straight_run), networks.load_run(out)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = run_io.read_csv(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == list(range(PER_UPDATE, TIMESTEPS + 1, PER_UPDATE))
    assert [r["session"] for r in rows] == ["0"] * 7 + ["1"]
    assert all(r["episode_return"] != "" or r["episodes"] in ("0", "0.0") for r in rows)
    summary = run_io.read_json(out / "summary.json")
    assert summary["resumed_from_env_steps"] == 7 * PER_UPDATE
    assert summary["eval"] == run_io.read_json(straight_run / "summary.json")["eval"]


def test_resume_with_no_readable_checkpoint_is_a_clear_error(straight_run, tmp_path, capsys, nothing_runs):
    out = tmp_path / "ruined"
    shutil.copytree(straight_run, out)
    for f in out.glob("checkpoints*/*/meta/*"):
        f.write_bytes(b"\x00garbage")
    rc, err = _run_main(train.main, [*TINY, "--out", out, "--resume", "--timesteps", TIMESTEPS + PER_UPDATE], capsys)
    assert rc == 2 and "no readable checkpoint" in err and "checkpoints/6" in err, err
    assert not list(out.glob("checkpoints*/*.unreadable"))  # checking changes nothing
