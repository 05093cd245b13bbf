"""experiments.sweep: the table writer, CI and claim verdicts on synthetic data (no training), bad-input
errors (fast), and one end-to-end smoke sweep in a subprocess: SIGKILLed after its first cell finished,
rerun to completion (finished cell skipped, interrupted cell resumed from its checkpoint), rerun again
(everything skipped, nothing rewritten).

The end-to-end part costs MJX compiles (tens of seconds each on 2 cores: env reset, training chunk and
evaluation per distinct cell), so it runs ONE 2 x 2 sweep (ppo, a2c x raw, wavelet, 1 seed) with two cells at
a time, and shares the suite's persistent compile cache.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import paper_results as paper
from experiments import claims, sweep, tables
from op3mjx import deploy, networks, run_dir, run_io

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------ paper transcription ---

STUDY_TEXT = REPO.parent / "shared" / "seeds" / "000_d7ca5cdccecd909d.txt"  # shared/ lies beside the checkout
STUDY_ALGO_NAMES = {"ppo": "PPO2", "trpo": "TRPO", "a2c": "A2C"}  # as the study's table captions name them


def test_paper_tables_cover_the_grid_and_each_average_is_the_mean_of_its_axes():
    """A mistyped digit in any of a row's four numbers breaks its mean: the study prints 6 decimals, so the
    mean of the three printed axes and the printed Average differ by at most 1e-6 (rounding of each)."""
    assert tuple(paper.PAPER_TABLES) == paper.ALGOS
    for algo, table in paper.PAPER_TABLES.items():
        assert tuple(table) == paper.PREPROCESSINGS
        for prep, (x, y, z, avg) in table.items():
            assert abs((x + y + z) / 3 - avg) <= 1e-6 + 1e-12, (algo, prep)


def _study_tables(text: str) -> dict[str, dict[str, tuple[float, ...]]]:
    """{algo: {method label: (Acc (x), Acc (y), Acc (z), Average)}} read from the study's Tables 3-5."""
    lines = text.splitlines()
    tables_read = {}
    for algo, number in paper.TABLE_NUMBERS.items():
        caption = f"Table {number}. Standard deviation of the {STUDY_ALGO_NAMES[algo]} training results."
        start = lines.index(caption)
        header = next(i for i in range(start, len(lines)) if lines[i].startswith("Method\t"))
        assert lines[header].split("\t") == ["Method", "Acc (x)", "Acc (y)", "Acc (z)", "Average"]
        rows = {}
        for line in lines[header + 1:]:
            if not line.strip():
                break
            label, *values = line.split("\t")
            rows[label] = tuple(float(v) for v in values)
        tables_read[algo] = rows
    return tables_read


@pytest.mark.skipif(not STUDY_TEXT.is_file(), reason=f"the study's text is not at {STUDY_TEXT}")
def test_paper_tables_and_claim_quotes_match_the_study_text():
    text = STUDY_TEXT.read_text(encoding="utf-8")
    study = _study_tables(text)
    for algo in paper.ALGOS:
        assert list(study[algo]) == [paper.METHOD_LABELS[p] for p in paper.PREPROCESSINGS], algo
        for prep in paper.PREPROCESSINGS:
            assert study[algo][paper.METHOD_LABELS[prep]] == paper.PAPER_TABLES[algo][prep], (algo, prep)
    prose = " ".join(text.split())
    for key, _, quote, _ in paper.CLAIMS:
        assert quote.startswith('"') and quote.endswith('"') and quote.strip('"') in prose, key


# ----------------------------------------------------------------------------------- statistics ---

def test_confidence_interval_is_t_based():
    est = claims.Estimate.of([1.0, 2.0, 3.0])
    assert est.mean == 2.0 and est.n == 3
    assert est.halfwidth == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-5)
    two = claims.Estimate.of([1.0, 3.0])
    assert two.halfwidth == pytest.approx(12.706205 * math.sqrt(2) / math.sqrt(2), rel=1e-5)
    one = claims.Estimate.of([1.5, None])
    assert one.n == 1 and one.halfwidth is None
    assert claims.fmt(one, 3) == "1.500" and claims.fmt(est, 2) == "2.00 ± 2.48"
    assert claims.Estimate.of([None, float("nan")]) is None


def test_compare_welch():
    lo, hi = claims.Estimate.of([1.0, 1.1, 0.9]), claims.Estimate.of([2.0, 2.1, 1.9])
    assert claims.compare(lo, hi)[0] == "lower"
    assert claims.compare(hi, lo)[0] == "higher"
    wide = claims.Estimate.of([0.0, 4.0, 2.0])
    assert claims.compare(wide, hi)[0] == "unresolved"
    assert claims.compare(claims.Estimate.of([1.0]), hi)[0] == "unresolved"  # no CI with one seed
    assert claims.compare(None, hi)[0] == "missing"
    exact = claims.Estimate(1.0, 1, exact=True)
    assert claims.compare(exact, claims.Estimate(1.1, 1, exact=True))[0] == "lower"


# ------------------------------------------------------------------------------ synthetic tables ---

def _row(algo, prep, seed, x, y, z, **extra):
    return {"algo": algo, "preprocess": prep, "seed": seed, "acc_std_x": x, "acc_std_y": y, "acc_std_z": z,
            "acc_std_avg": (x + y + z) / 3, "success_rate": extra.get("success", 0.5),
            "mean_return": extra.get("ret", 10.0), "mean_distance_m": extra.get("dist", 1.0),
            "training_time_s": extra.get("time", 100.0), "env_steps": 64, "env_steps_per_s": 1.0,
            "eval_episodes": 4, "eval_seed": 7, "terrain": "paper", "run_dir": f"cells/{algo}_{prep}_s{seed}"}


def _grid_rows(offsets=(-1e-4, 0.0, 1e-4), scale=1.0, overrides=None):
    """Every cell near the paper's numbers (one row per offset = seed); overrides[(algo, prep)] = avg shift."""
    rows = []
    for algo, table in paper.PAPER_TABLES.items():
        for prep, (x, y, z, _) in table.items():
            shift = (overrides or {}).get((algo, prep), 0.0)
            for seed, off in enumerate(offsets):
                d = off * scale + shift
                rows.append(_row(algo, prep, seed, x + d, y + d, z + d))
    return rows


def _md_table(md: str, heading: str) -> dict[str, list[str]]:
    """{first column: cells} of the markdown table under the heading containing `heading`."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## ") and heading in line)
    table = {}
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            table[cells[0]] = cells[1:]
    return table


def test_table_writer_puts_numbers_in_the_right_cells(tmp_path):
    rows = [
        _row("ppo", "raw", 0, 1.0, 2.0, 3.0, success=0.25, ret=5.0, dist=0.5, time=10.0),
        _row("ppo", "raw", 1, 1.2, 2.2, 3.2, success=0.75, ret=7.0, dist=0.7, time=30.0),
        _row("ppo", "wavelet", 0, 0.5, 0.6, 0.7, success=1.0, ret=50.0, dist=1.4, time=20.0),
        _row("trpo", "fuzzy_b", 3, 4.0, 5.0, 6.0),
        {**_row("default_gait", "none", None, 9.0, 8.0, 7.0, success=0.0, ret=-3.0, dist=0.25, time=0.0),
         "run_dir": "baseline.json"},
    ]
    for r, device in zip(rows, ["NVIDIA H200", "NVIDIA H100 80GB HBM3", "NVIDIA H200", None, "NVIDIA H200"]):
        r["device"] = device  # a sweep resumed on other machines
    path = tmp_path / "summary.csv"
    tables.write_summary_csv(path, rows)
    back = tables.read_summary_csv(path)
    assert [r["algo"] for r in back] == ["ppo", "ppo", "ppo", "trpo", "default_gait"]
    assert back[0]["seed"] == 0 and back[4]["seed"] is None and back[1]["acc_std_x"] == 1.2
    assert back[1]["device"] == "NVIDIA H100 80GB HBM3" and back[3]["device"] == ""
    md = tables.build_markdown(back, {"preset": "cpu", "small_scale": True, "device": {"platform": "cpu", "kind": "cpu"},
                                      "settings": {"terrain": "paper", "num_envs": 4}, "grid": {"seeds": [0, 1]}})
    assert "NOT the paper-scale result" in md
    assert ("Devices: NVIDIA H200 (ppo/raw s0, ppo/wavelet s0, the baseline); NVIDIA H100 80GB HBM3 (ppo/raw s1); "
            "not recorded (trpo/fuzzy_b s3). This summary was written on cpu (cpu).") in md.splitlines()
    header = [c.strip() for c in tables.TABLE_HEADER]
    ppo = _md_table(md, "PPO")
    col = {h: i - 1 for i, h in enumerate(header)}
    hw = 12.706205 * (0.2 / math.sqrt(2)) / math.sqrt(2)  # t_{0.975, 1} x sd(1.0, 1.2) / sqrt(2) = 1.2706
    assert ppo["Original"][col["Acc (x)"]] == f"1.100 ± {hw:.3f}"
    assert ppo["Original"][col["Acc (z)"]] == f"3.100 ± {hw:.3f}"
    assert ppo["Original"][col["Average"]] == f"2.100 ± {hw:.3f}"
    assert ppo["Original"][col["Success rate"]] == f"0.50 ± {12.706205 * 0.5 / math.sqrt(2) / math.sqrt(2):.2f}"
    assert ppo["Original"][col["Training time (s)"]] == f"20 ± {12.706205 * (20 / math.sqrt(2)) / math.sqrt(2):.0f}"
    assert ppo["Original"][col["Seeds"]] == "2"
    assert ppo["Wavelet"][col["Acc (y)"]] == "0.600"  # one seed: the value alone
    assert ppo["Wavelet"][col["Mean return"]] == "50.00" and ppo["Wavelet"][col["Distance (m)"]] == "1.400"
    assert ppo["Fuzzy (type A)"][col["Acc (x)"]] == "–" and ppo["Fuzzy (type A)"][col["Seeds"]] == "0"
    # the paper's own numbers side by side
    assert ppo["Original"][col["Paper Acc (x)"]] == "0.831738"
    assert ppo["Fuzzy (type B)"][col["Paper Average"]] == "1.37437"
    assert ppo["Default gait (untrained)"][col["Acc (x)"]] == "9.000"
    assert ppo["Default gait (untrained)"][col["Average"]] == "8.000"
    trpo = _md_table(md, "TRPO")
    assert trpo["Fuzzy (type B)"][col["Acc (z)"]] == "6.000"
    assert trpo["Fuzzy (type B)"][col["Paper Acc (y)"]] == "0.917111"
    assert "A2C" not in [line for line in md.splitlines() if line.startswith("## ")]
    # claims: one seed / missing cells -> inconclusive
    claims = _md_table(md, "Claims")
    claims.pop("Claim")  # the header
    assert len(claims) == 5 and all(v[2].startswith("**inconclusive**; ") for v in claims.values()), claims
    assert all(v[4] == "reproduced" for v in claims.values())  # on the paper's own numbers


def _verdicts(rows):
    agg = tables.aggregate(rows)
    return {c["key"]: c["verdict"] for c in claims.claim_verdicts({k: v["acc_std_avg"] for k, v in agg.items()})}


def test_claims_on_the_papers_own_numbers_are_reproduced():
    assert set(_verdicts(_grid_rows()).values()) == {"reproduced"}
    exact = {c["key"]: c["verdict"] for c in claims.claim_verdicts(tables.paper_estimates())}
    assert set(exact.values()) == {"reproduced"}


def test_claims_contradicted_or_unresolved():
    # wavelet clearly worse than raw for TRPO: claims 1 and 4 fail (PPO + wavelet no longer lowest? no: the
    # shift is on TRPO), claim 1 not reproduced
    v = _verdicts(_grid_rows(overrides={("trpo", "wavelet"): +0.2}))
    assert v["wavelet_lowers_all"] == "not reproduced"
    assert v["ppo_wavelet_lowest"] == "reproduced" and v["fuzzy_raises_ppo"] == "reproduced"
    # fuzzy lowers PPO instead of raising it
    v = _verdicts(_grid_rows(overrides={("ppo", "fuzzy_a"): -0.2}))
    assert v["fuzzy_raises_ppo"] == "not reproduced"
    assert v["ppo_wavelet_lowest"] == "not reproduced"  # PPO + fuzzy A is now lower than PPO + wavelet
    # TRPO + fuzzy B pushed to the middle of the pack: not among the best
    v = _verdicts(_grid_rows(overrides={("trpo", "fuzzy_b"): +0.07}))
    assert v["trpo_fuzzy_b_among_best"] == "not reproduced"
    # huge spread over seeds: nothing is significant
    v = _verdicts(_grid_rows(offsets=(-1.0, 0.0, 1.0)))
    assert set(v.values()) == {"inconclusive"}
    # one seed per cell: no CI, inconclusive
    assert set(_verdicts(_grid_rows(offsets=(0.0,))).values()) == {"inconclusive"}
    # a sub-grid lacks cells the claims need
    sub = [r for r in _grid_rows() if r["algo"] != "a2c"]
    v = _verdicts(sub)
    assert v["wavelet_lowers_all"] == "inconclusive" and v["trpo_fuzzy_b_among_best"] == "inconclusive"
    assert v["fuzzy_raises_ppo"] == "reproduced"


def test_among_best_evidence_names_each_other_cell_once():
    """The rank claim's evidence splits the 11 other cells into lower / unresolved / higher, each once."""
    agg = tables.aggregate(_grid_rows(overrides={("trpo", "fuzzy_b"): +0.07}))
    claim = {c["key"]: c for c in claims.claim_verdicts({k: v["acc_std_avg"] for k, v in agg.items()})}
    evidence = claim["trpo_fuzzy_b_among_best"]["evidence"].split(" (best quarter")[0]
    groups = dict(part.split(": ", 1) for part in evidence.split("; ")[1:])
    assert list(groups) == ["significantly lower", "unresolved", "significantly higher"]
    named = [c for g in groups.values() if g != "none" for c in g.split(", ")]
    assert len(named) == len(set(named)) == 11 and "TRPO + Fuzzy (type B)" not in named
    assert len(groups["significantly lower"].split(", ")) >= 3  # why it is "not reproduced"


def test_claims_note_on_cells_without_a_ci():
    """One seed everywhere: every claim inconclusive; some cells with one seed: a claim can still fail."""
    meta = {"preset": "paper", "settings": {}, "grid": {}}
    one_seed = tables.build_markdown(_grid_rows(offsets=(0.0,)), meta)
    assert "so every claim is inconclusive" in one_seed
    # PPO + fuzzy A (3 seeds) clearly below PPO + wavelet (3 seeds); A2C + fuzzy B down to one seed
    rows = [r for r in _grid_rows(overrides={("ppo", "fuzzy_a"): -0.2})
            if not (r["algo"] == "a2c" and r["preprocess"] == "fuzzy_b" and r["seed"] > 0)]
    mixed = tables.build_markdown(rows, meta)
    assert "so every claim is inconclusive" not in mixed
    assert "Cells with fewer than 2 seeds have no confidence interval" in mixed
    claims = _md_table(mixed, "Claims")
    verdicts = {k: v[2] for k, v in claims.items() if k != "Claim"}
    assert verdicts["PPO + wavelet is the lowest of all"].startswith("**not reproduced**; "), verdicts
    full = tables.build_markdown(_grid_rows(), meta)
    assert "Cells with fewer than 2 seeds" not in full and "so every claim is inconclusive" not in full


# ------------------------------------------------------------------------------------- bad input ---

def test_unknown_names_are_clear_errors_before_any_work(tmp_path, capsys):
    out = tmp_path / "sw"
    assert sweep.main(["--algos", "ppo,sac", "--preset", "smoke", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "'sac'" in err and "ppo, trpo, a2c" in err
    assert sweep.main(["--preprocess", "raw,fft", "--preset", "smoke", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "'fft'" in err and "raw, wavelet, fuzzy_a, fuzzy_b" in err
    assert sweep.main(["--terrain", "moon", "--preset", "smoke", "--out", str(out)]) == 2
    assert "paper_x4" in capsys.readouterr().err
    assert sweep.main(["--seeds", "a", "--preset", "smoke", "--out", str(out)]) == 2
    assert not out.exists()


# ------------------------------------------------------------------------------------- devices ---

def test_a_cell_resumed_on_another_card_names_both(tmp_path):
    h200, h100 = {"platform": "gpu", "kind": "NVIDIA H200"}, {"platform": "gpu", "kind": "NVIDIA H100 80GB HBM3"}
    summary = {"device": h100}  # written by the last session, which evaluated it
    (tmp_path / "config.json").write_text(json.dumps({"sessions": [{"device": h200}, {"device": h100}]}))
    assert sweep.cell_devices(tmp_path, summary) == "NVIDIA H200 + NVIDIA H100 80GB HBM3"
    (tmp_path / "config.json").write_text(json.dumps({"sessions": [{"device": h100}, {"device": h100}]}))
    assert sweep.cell_devices(tmp_path, summary) == "NVIDIA H100 80GB HBM3"
    (tmp_path / "config.json").write_text(json.dumps({"sessions": [{"started_at": "t"}]}))  # sessions without it
    assert sweep.cell_devices(tmp_path, summary) == "NVIDIA H100 80GB HBM3"
    (tmp_path / "config.json").write_text("{half")  # corrupt: the summary's device
    assert sweep.cell_devices(tmp_path, summary) == "NVIDIA H100 80GB HBM3"
    (tmp_path / "config.json").unlink()
    assert sweep.cell_devices(tmp_path, {}) is None


def test_cells_run_one_per_gpu_on_a_host_of_several():
    assert sweep.device_slots("cpu", 0, None, 2, None) == (2, (), None)  # CPU: the preset's processes
    assert sweep.device_slots("cpu", 0, 3, 2, "0,1") == (3, (), None)
    assert sweep.device_slots("gpu", 1, None, 1, None) == (1, (), None)
    jobs, gpus, note = sweep.device_slots("gpu", 1, 2, 1, None)
    assert (jobs, gpus) == (1, ()) and "compete" in note
    jobs, gpus, note = sweep.device_slots("gpu", 4, None, 1, None)  # default: every GPU, one cell each
    assert (jobs, gpus) == (4, ("0", "1", "2", "3")) and "one per GPU" in note
    assert sweep.device_slots("gpu", 4, 2, 1, None)[:2] == (2, ("0", "1", "2", "3"))
    jobs, gpus, note = sweep.device_slots("gpu", 2, 8, 1, "5, 7")  # the GPUs the sweep was given
    assert (jobs, gpus) == (2, ("5", "7")) and "more than the GPUs" in note
    jobs, gpus, note = sweep.device_slots("gpu", 4, 1, 1, None)  # one cell at a time over all GPUs
    assert (jobs, gpus) == (1, ()) and "spread over all" in note


def test_on_several_gpus_the_sweep_process_keeps_to_one_without_preallocating(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep.cli, "probe_backend", lambda: ("gpu", 2))  # what a host of two GPUs answers
    for key in ("CUDA_VISIBLE_DEVICES", "XLA_PYTHON_CLIENT_PREALLOCATE"):  # undone after the test
        monkeypatch.setenv(key, "")
        monkeypatch.delenv(key)
    assert sweep.main(["--preset", "smoke", "--algos", "ppo", "--preprocess", "raw", "--out", str(tmp_path / "sw"),
                       "--dry-run"]) == 0
    assert "2 cells at a time, one per GPU (0,1)" in capsys.readouterr().out
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "0" and os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"


def test_a_gpu_worker_takes_a_free_gpu_and_gives_it_back():
    import queue
    saved = dict(os.environ)
    free = queue.Queue()
    for gpu in ("3", "5"):
        free.put(gpu)
    try:
        os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # as the sweep's own process runs
        env = sweep.worker_gpu_env({"XLA_PYTHON_CLIENT_PREALLOCATE": None})
        assert sweep.claim_gpu(free, env) == "3"
        assert os.environ["CUDA_VISIBLE_DEVICES"] == "3" and free.qsize() == 1
        assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in os.environ  # the user's (unset): preallocated
        assert os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"] == sweep.WORKER_GPU_MEM_FRACTION
        sweep.release_gpu()
        sweep.release_gpu()  # given back once only
        assert sorted(free.get_nowait() for _ in range(free.qsize())) == ["3", "5"]
    finally:
        os.environ.clear()
        os.environ.update(saved)
    assert sweep.worker_gpu_env({"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.3", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
                                ) == {"XLA_PYTHON_CLIENT_PREALLOCATE": "false", "XLA_PYTHON_CLIENT_MEM_FRACTION": "0.3"}


def test_out_folder_of_another_sweep_is_refused(tmp_path, capsys):
    out = tmp_path / "sw"
    out.mkdir()
    args = sweep.build_parser().parse_args(["--preset", "smoke"])
    settings, _, _ = sweep.resolve_settings(args, "smoke")
    other = dict(settings, timesteps=settings["timesteps"] * 2)
    (out / "config.json").write_text(json.dumps({"format": sweep.FORMAT, "settings": other}))
    before = (out / "config.json").read_text()
    assert sweep.main(["--preset", "smoke", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "holds a different sweep" in err and "timesteps" in err and "another --out" in err
    assert (out / "config.json").read_text() == before
    (out / "config.json").write_text(json.dumps({"format": "op3mjx.train/1", "run_config": {}}))
    assert sweep.main(["--preset", "smoke", "--out", str(out)]) == 2
    assert "op3mjx.train run" in capsys.readouterr().err
    # a sweep written before the settings named the physics ran in the old default (2 iterations, eulerdamp on)
    old_physics = {k: v for k, v in settings.items() if k != "sim"}
    (out / "config.json").write_text(json.dumps({"format": sweep.FORMAT, "settings": old_physics}))
    assert sweep.main(["--preset", "smoke", "--out", str(out), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "holds a different sweep (sim: {" in err and "'iterations': 2" in err and "'iterations': 1" in err
    # the same settings are accepted (dry run: nothing is written)
    (out / "config.json").write_text(json.dumps({"format": sweep.FORMAT, "settings": settings}))
    assert sweep.main(["--preset", "smoke", "--out", str(out), "--dry-run"]) == 0
    assert "12 cells" in capsys.readouterr().out


def test_cells_cut_mid_training_run_first(tmp_path, capsys):
    """A cell with a checkpoint (full or portable) runs before any new cell; finished ones not at all."""
    out = tmp_path / "sw"
    args = ["--preset", "smoke", "--algos", "ppo,a2c", "--preprocess", "raw,wavelet", "--out", str(out)]
    plan = sweep.make_plan(sweep.build_parser().parse_args(args), "smoke")
    cells = {c.name: Path(c.run_config.out_dir) for c in plan.cells}
    assert [c.name for c in sweep.cells_to_run(plan)] == ["ppo_raw_s0", "ppo_wavelet_s0", "a2c_raw_s0",
                                                        "a2c_wavelet_s0"]
    (cells["a2c_wavelet_s0"] / "checkpoints_portable" / "3").mkdir(parents=True)
    (cells["a2c_raw_s0"] / "checkpoints" / "2").mkdir(parents=True)
    cells["ppo_raw_s0"].mkdir(parents=True)
    (cells["ppo_raw_s0"] / "summary.json").write_text(json.dumps({"eval": {}}))  # trained, records not yet: still to do
    for name in ("a2c_raw_s0", "a2c_wavelet_s0"):  # a cut cell's params (of an earlier session) change nothing
        (cells[name] / networks.PARAMS_FILE).write_bytes(b"")
    assert run_dir.checkpointed_update(cells["a2c_wavelet_s0"]) == 3
    assert [c.name for c in sweep.cells_to_run(plan)] == ["a2c_raw_s0", "a2c_wavelet_s0", "ppo_raw_s0",
                                                        "ppo_wavelet_s0"]
    assert sweep.main([*args, "--dry-run"]) == 0
    assert ("to run, in this order: a2c_raw_s0 (cut at update 2), a2c_wavelet_s0 (cut at update 3), "
            "ppo_raw_s0, ppo_wavelet_s0") in capsys.readouterr().out
    # finished, not a record cell, killed before its policy export landed: still to do, for the export alone
    a2c = cells["a2c_raw_s0"]
    shutil.rmtree(a2c / "checkpoints")
    (a2c / "summary.json").write_text(json.dumps({"eval": {}}))
    assert [c.name for c in sweep.cells_to_run(plan)] == ["a2c_wavelet_s0", "ppo_raw_s0", "ppo_wavelet_s0",
                                                        "a2c_raw_s0"]
    (a2c / sweep.POLICY_EXPORT_DIR).mkdir()
    (a2c / sweep.POLICY_EXPORT_DIR / deploy.POLICY_FILE).write_text("{}")
    assert "a2c_raw_s0" not in [c.name for c in sweep.cells_to_run(plan)]
    (a2c / sweep.POLICY_EXPORT_DIR / deploy.POLICY_FILE).unlink()
    (a2c / networks.PARAMS_FILE).unlink()  # merged without its weights: nothing to export from
    assert "a2c_raw_s0" not in [c.name for c in sweep.cells_to_run(plan)]


def test_plan_order_first_seed_then_later_seeds_by_preprocessing(tmp_path):
    """The first seed of every cell (the figures' cells first), then the other seeds by preprocessing,
    algorithm and seed, so cells sharing compiled programs are neighbours; a cut cell still goes first."""
    out = tmp_path / "sw"
    args = ["--preset", "smoke", "--algos", "ppo,a2c", "--preprocess", "raw,wavelet", "--seeds", "0-2",
            "--out", str(out)]
    plan = sweep.make_plan(sweep.build_parser().parse_args(args), "smoke")
    names = [c.name for c in plan.cells]
    assert names == ["ppo_raw_s0", "ppo_wavelet_s0", "a2c_raw_s0", "a2c_wavelet_s0",
                     "ppo_raw_s1", "ppo_raw_s2", "a2c_raw_s1", "a2c_raw_s2",
                     "ppo_wavelet_s1", "ppo_wavelet_s2", "a2c_wavelet_s1", "a2c_wavelet_s2"]
    assert [c.record for c in plan.cells[:4]] == [True, True, False, False]
    (Path(plan.cells[-1].run_config.out_dir) / "checkpoints_portable" / "5").mkdir(parents=True)
    assert [c.name for c in sweep.cells_to_run(plan)] == ["a2c_wavelet_s2"] + names[:-1]


def test_seeds_parsing_and_cell_validation(capsys):
    assert sweep.parse_seeds(["0,1", "3-4"]) == (0, 1, 3, 4)
    with pytest.raises(sweep.SweepError, match="twice"):
        sweep.parse_seeds(["1,1"])
    # sizes that train.run would reject are reported before any work, naming the cell
    assert sweep.main(["--preset", "smoke", "--algos", "ppo", "--num-envs", "3", "--dry-run",
                       "--out", os.path.join(tempfile.gettempdir(), "op3mjx_sweep_never_written")]) == 2
    assert "ppo_raw_s0" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ end to end ---

E2E_ARGS = ["--preset", "smoke", "--algos", "ppo,a2c", "--preprocess", "raw,wavelet", "--seeds", "0", "--jobs", "2"]
E2E_CELLS = ("ppo_raw_s0", "ppo_wavelet_s0", "a2c_raw_s0", "a2c_wavelet_s0")
RECORD_CELLS = ("ppo_raw_s0", "ppo_wavelet_s0")  # smoke: figure records for PPO, one per preprocessing


def _sweep_cmd(out):
    return [sys.executable, "-m", "experiments.sweep", *E2E_ARGS, "--out", str(out)]


def _env():
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    env["JAX_COMPILATION_CACHE_DIR"] = os.environ.get(
        "OP3MJX_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "op3mjx_test_jax_cache"))
    return env


def _has_checkpoint(run_dir: Path) -> bool:
    ckpt = run_dir / "checkpoints"
    return ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "out"
    log1 = out.parent / "run1.log"
    t0 = time.time()
    with open(log1, "w") as f:
        proc = subprocess.Popen(_sweep_cmd(out), cwd=REPO, env=_env(), stdout=f, stderr=subprocess.STDOUT)
        first = None
        interrupted = None
        deadline = time.time() + 1800  # a cell's compiles take 8-11 min on 2 cores when another process shares them
        try:
            while time.time() < deadline and proc.poll() is None:
                done = [c for c in E2E_CELLS if (out / "cells" / c / "summary.json").is_file()
                        and (c not in RECORD_CELLS or (out / "records" / f"{c}.json").is_file())]
                if done and first is None:
                    first, t_first = done[0], time.time()
                if first is not None:
                    mid = [c for c in E2E_CELLS if c not in done and _has_checkpoint(out / "cells" / c)
                           and not (out / "cells" / c / "summary.json").is_file()]
                    if mid or time.time() - t_first > 60:
                        interrupted = mid[0] if mid else None
                        break
                time.sleep(0.2)
        finally:  # also when the test fails: no sweep left running
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
    assert first is not None, log1.read_text()[-4000:]
    assert proc.returncode == -signal.SIGKILL, log1.read_text()[-4000:]
    time.sleep(2.0)  # the workers notice their parent is gone and exit (within 0.5 s)
    workers = [int(p) for p in re.findall(r"worker process (\d+) ready", log1.read_text())]
    assert workers, log1.read_text()[-3000:]
    for pid in workers:  # none left running (gone, or a zombie waiting for init to reap it)
        status = Path(f"/proc/{pid}/status")
        if status.exists():
            state = re.search(r"State:\s+(\S)", status.read_text())
            assert state is None or state.group(1) in "ZX", (pid, status.read_text()[:300])
    killed_time = time.time() - t0
    assert (out / sweep.LOCK_FILE).is_file()  # left behind by the killed sweep: stale, taken over below
    first_summary = out / "cells" / first / "summary.json"
    first_records = out / "records" / f"{first}.npz"
    records_stamp = first_records.stat().st_mtime_ns if first_records.is_file() else None
    stamp = {c: (out / "cells" / c / "summary.json").stat().st_mtime_ns for c in E2E_CELLS
             if (out / "cells" / c / "summary.json").is_file()}
    metrics_before = (out / "cells" / first / "metrics.csv").read_text()
    (out / f".summary.csv.tmp.{proc.pid}").write_text("half")  # as if killed while writing it
    t1 = time.time()
    run2 = subprocess.run(_sweep_cmd(out), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=1200)
    resumed_time = time.time() - t1
    assert run2.returncode == 0, run2.stdout[-4000:] + run2.stderr[-4000:]
    return dict(out=out, first=first, interrupted=interrupted, stamp=stamp, run2=run2, first_summary=first_summary,
                first_records=first_records, records_stamp=records_stamp,
                metrics_before=metrics_before, killed_time=killed_time, resumed_time=resumed_time)


def test_killed_sweep_resumes_without_retraining_finished_cells(killed_and_resumed):
    r = killed_and_resumed
    log = r["run2"].stdout
    first = r["first"]
    assert re.search(rf"cell \d/4 {first.split('_')[0]}/{first.split('_')[1]} seed 0: skipped \(finished", log), log
    assert r["first_summary"].stat().st_mtime_ns == r["stamp"][first]  # not retrained, not rewritten
    assert (r["out"] / "cells" / first / "metrics.csv").read_text() == r["metrics_before"]
    if r["records_stamp"] is not None:  # its figure records were not redone either
        assert r["first_records"].stat().st_mtime_ns == r["records_stamp"]
    assert not (r["out"] / sweep.LOCK_FILE).exists()  # released at the end
    if r["interrupted"] is not None:  # killed with checkpoints but no summary: resumed, not restarted
        algo, prep, _ = r["interrupted"].split("_")
        assert re.search(rf"{algo}/{prep} seed 0: resumed from checkpoint", log), log
        cfg = json.loads((r["out"] / "cells" / r["interrupted"] / "config.json").read_text())
        assert len(cfg["sessions"]) == 2 and cfg["sessions"][1]["resumed_from_update"] >= 1
    assert "NOT the paper-scale result" in log


def test_sweep_writes_every_output(killed_and_resumed):
    from op3mjx import run_config
    out = killed_and_resumed["out"]
    rows = tables.read_summary_csv(out / "summary.csv")
    assert [(r["algo"], r["preprocess"]) for r in rows] == [
        ("default_gait", "none"), ("ppo", "raw"), ("ppo", "wavelet"), ("a2c", "raw"), ("a2c", "wavelet")]
    for r in rows:
        assert r["eval_episodes"] == 2 and r["eval_seed"] == run_config.EVAL_SEED  # the same held episodes
        for k in (*tables.ACC_COLUMNS, "success_rate", "mean_return", "mean_distance_m"):
            assert r[k] is not None and math.isfinite(r[k]), (r, k)
        assert r["acc_std_avg"] == pytest.approx((r["acc_std_x"] + r["acc_std_y"] + r["acc_std_z"]) / 3, rel=1e-5)
        assert r["device"] == "cpu"  # where each row was trained and evaluated
    for r in rows[1:]:
        summary = json.loads((out / r["run_dir"] / "summary.json").read_text())
        assert r["acc_std_z"] == pytest.approx(summary["eval"]["acc_std_z"])
        assert r["training_time_s"] > 0 and r["env_steps"] >= 32
        # over all the cell's sessions (a resumed cell's is more than its last session's)
        assert r["training_time_s"] == pytest.approx(summary["training_time_total_s"])
        # its policy, exported for a robot's CPU, acts as the trained one did on the run's check observations
        policy = deploy.Policy.load(out / r["run_dir"] / sweep.POLICY_EXPORT_DIR)
        assert (policy.algo, policy.preprocessing) == (r["algo"], r["preprocess"])
        with np.load(out / r["run_dir"] / "policy_check.npz") as z:
            np.testing.assert_allclose(policy.action(z["obs"]), z["actions"], atol=1e-4)
    md = (out / "summary.md").read_text()
    assert "## Table 3 (ours). PPO" in md and "## Table 5 (ours). A2C" in md and "## Claims of section 4.1" in md
    assert "0.831738" in md and "NOT the paper-scale result" in md
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["format"] == sweep.FORMAT and cfg["preset"] == "smoke"
    assert cfg["grid"] == {"algos": ["ppo", "a2c"], "preprocess": ["raw", "wavelet"], "seeds": [0]}
    assert {"jax", "mujoco", "brax"} <= set(cfg["versions"]) and cfg["device"]["platform"] == "cpu"
    assert len(cfg["sessions"]) >= 2 and "experiments.sweep" in cfg["command"]
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert {"learning_curves_ppo.png", "learning_curves_a2c.png", "acc_raw.png", "acc_wavelet.png", "gait_params.png", "success_rate.png",
            "acc_std_avg.png"} <= figs
    for name in ("ppo_raw_s0", "ppo_wavelet_s0", "default_gait"):  # figure records: PPO per preprocessing
        with np.load(out / "records" / f"{name}.npz") as z:
            assert z["acc"].shape[1:] == (128, 3) and z["gait"].shape[1:] == (6,)
            assert z["acc"].shape[0] == z["active"].shape[0] == 8  # episode_steps of the smoke preset
    assert not list(out.rglob(".*.tmp.*"))  # no temporary file left behind, the killed sweep's removed:
    assert f"removed {out}/.summary.csv.tmp." in killed_and_resumed["run2"].stdout


def test_rerun_of_a_finished_sweep_skips_everything(killed_and_resumed):
    out = killed_and_resumed["out"]
    stamps = {c: (out / "cells" / c / "summary.json").stat().st_mtime_ns for c in E2E_CELLS}
    rec = (out / "records" / "ppo_raw_s0.npz").stat().st_mtime_ns
    base = (out / "baseline.json").stat().st_mtime_ns
    csv_before = (out / "summary.csv").read_text()
    t0 = time.time()
    run = subprocess.run(_sweep_cmd(out), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300)
    elapsed = time.time() - t0
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert run.stdout.count("skipped (finished") == 4, run.stdout
    assert "baseline (default gait): skipped" in run.stdout
    assert {c: (out / "cells" / c / "summary.json").stat().st_mtime_ns for c in E2E_CELLS} == stamps
    assert (out / "records" / "ppo_raw_s0.npz").stat().st_mtime_ns == rec
    assert (out / "baseline.json").stat().st_mtime_ns == base
    assert (out / "summary.csv").read_text() == csv_before
    assert elapsed < 0.5 * killed_and_resumed["resumed_time"] + 30, elapsed  # nothing trained or compiled


def test_report_only_rewrites_the_report_and_trains_nothing(killed_and_resumed, tmp_path, capsys):
    src = killed_and_resumed["out"]
    out = tmp_path / "merged"  # as if the cells had been copied in from other machines
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("checkpoints", "tb"))
    for name in ("summary.csv", "summary.md"):
        (out / name).unlink()
    shutil.rmtree(out / "figures")
    stamps = {c: (out / "cells" / c / "summary.json").stat().st_mtime_ns for c in E2E_CELLS}
    config = json.loads((out / "config.json").read_text())  # as if the last sweep to train here ran other seeds
    run_io.write_json(out / "config.json", {**config, "grid": {**config["grid"], "seeds": [1]}})
    config_before = (out / "config.json").read_text()
    assert sweep.main([*E2E_ARGS, "--out", str(out), "--report-only"]) == 0
    log = capsys.readouterr().out
    assert "report of 4 of 4 cells (+ the baseline: yes); nothing trained" in log and "started" not in log, log
    assert (out / "summary.csv").read_text() == (src / "summary.csv").read_text()  # the same rows, same order
    md = (out / "summary.md").read_text()
    assert f"--out {out}`" in md and "This summary was written on cpu (cpu)." in md
    assert ", seeds = 0." in md and "--seeds 0 " in md, md[:800]  # the Settings line's grid is the Rerun line's
    assert _md_table(md, "PPO") == _md_table((src / "summary.md").read_text(), "PPO")
    assert {p.name for p in (out / "figures").glob("*.png")} == {p.name for p in (src / "figures").glob("*.png")}
    assert {c: (out / "cells" / c / "summary.json").stat().st_mtime_ns for c in E2E_CELLS} == stamps
    assert (out / "config.json").read_text() == config_before and not (out / sweep.LOCK_FILE).exists()
    # a folder with no sweep in it, or another sweep's, is a clear error
    assert sweep.main([*E2E_ARGS, "--out", str(tmp_path / "empty"), "--report-only"]) == 2
    assert "holds no sweep" in capsys.readouterr().err
    assert sweep.main([*E2E_ARGS, "--timesteps", "48", "--out", str(out), "--report-only"]) == 2
    assert "holds a different sweep" in capsys.readouterr().err


def test_report_only_with_videos_films_each_algorithms_best_cell(killed_and_resumed, tmp_path, capsys):
    out = tmp_path / "filmed"
    shutil.copytree(killed_and_resumed["out"], out, ignore=shutil.ignore_patterns("checkpoints", "tb"))
    assert sweep.main([*E2E_ARGS, "--out", str(out), "--report-only", "--no-figures", "--videos", "1"]) == 0
    films = json.loads((out / "figures" / "videos.json").read_text())
    rows = {(r["algo"], r["preprocess"]): float(r["success_rate"])
            for r in csv.DictReader((out / "summary.csv").open()) if r["seed"]}
    assert sorted(f["algo"] for f in films) == ["a2c", "ppo"]
    for f in films:  # the best cell of its algorithm, filmed once on the sweep's terrain
        assert f["held_success_rate"] == pytest.approx(max(v for (a, _), v in rows.items() if a == f["algo"]))
        assert f["terrain"] == "flat" and f["tries"] == 1 and f["video"] == f"figures/video_{f['algo']}.mp4"
        assert (out / f["video"]).stat().st_size > 0
    assert "videos: " in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_:
        sweep.main([*E2E_ARGS, "--out", str(out), "--report-only", "--videos", "0"])
    assert exit_.value.code == 2 and "must be >= 1" in capsys.readouterr().err


def test_merge_from_copies_only_finished_cells_of_the_same_sweep(killed_and_resumed, tmp_path, capsys):
    done = killed_and_resumed["out"]
    src = tmp_path / "device"  # what a cut device call brings back: one cell trained halfway, a stale lock
    shutil.copytree(done, src, ignore=shutil.ignore_patterns("checkpoints"))  # the tarball has no full ones
    (src / "cells" / "a2c_wavelet_s0" / "summary.json").unlink()
    cut_at = run_dir.checkpointed_update(src / "cells" / "a2c_wavelet_s0")  # its portable checkpoint's update
    assert cut_at >= 1
    (src / sweep.LOCK_FILE).write_text(str(os.getpid()))
    out = tmp_path / "here"  # this machine's copy: one cell finished, one attempt unfinished, no baseline yet
    (out / "cells").mkdir(parents=True)
    shutil.copy(done / "config.json", out / "config.json")
    shutil.copytree(done / "cells" / "ppo_raw_s0", out / "cells" / "ppo_raw_s0")
    (out / "cells" / "ppo_wavelet_s0").mkdir()
    (out / "cells" / "ppo_wavelet_s0" / "config.json").write_text("{}")
    kept = (out / "cells" / "ppo_raw_s0" / "summary.json").stat().st_mtime_ns
    assert sweep.main([*E2E_ARGS, "--out", str(out), "--merge-from", str(src)]) == 0
    assert "merged from" in capsys.readouterr().out
    for c in ("ppo_wavelet_s0", "a2c_raw_s0"):
        assert (out / "cells" / c / "summary.json").read_text() == (done / "cells" / c / "summary.json").read_text()
    assert (out / "cells" / "ppo_raw_s0" / "summary.json").stat().st_mtime_ns == kept
    cut = out / "cells" / "a2c_wavelet_s0"  # cut there: copied with its portable checkpoint, unfinished
    assert run_dir.checkpointed_update(cut) == cut_at and not (cut / "summary.json").exists()
    for c in ("ppo_wavelet_s0", "a2c_raw_s0"):  # copied without what only a resume or TensorBoard needs
        assert (done / "cells" / c / "tb").is_dir() and not (out / "cells" / c / "tb").exists()
        assert _has_checkpoint(done / "cells" / c) and not (out / "cells" / c / "checkpoints").exists()
        assert not (out / "cells" / c / "checkpoints_portable").exists()
    assert not list(out.rglob(".*.merging")) and not list(out.rglob(".*.replaced"))
    assert (out / "records" / "ppo_wavelet_s0.npz").read_bytes() == (done / "records" / "ppo_wavelet_s0.npz").read_bytes()
    assert not (out / "records" / "ppo_raw_s0.json").exists()  # not taken for a cell that was not copied
    assert (out / "baseline.json").read_text() == (done / "baseline.json").read_text()
    assert json.loads((out / "config.json").read_text())["merges"][-1]["copied"] == [
        "ppo_wavelet_s0", "a2c_raw_s0", f"a2c_wavelet_s0 (cut at update {cut_at})", "baseline"]
    expected = [r for r in tables.read_summary_csv(done / "summary.csv") if r["run_dir"] != "cells/a2c_wavelet_s0"]
    assert tables.read_summary_csv(out / "summary.csv") == expected
    assert not (out / sweep.LOCK_FILE).exists()
    # the next sweep here resumes the cut cell from its portable checkpoint and finishes the grid
    for name in ("ppo_raw_s0.npz", "ppo_raw_s0.json"):
        shutil.copy(done / "records" / name, out / "records" / name)
    assert sweep.main([*E2E_ARGS, "--jobs", "1", "--out", str(out), "--no-figures"]) == 0
    log = capsys.readouterr().out
    assert "a2c/wavelet seed 0: resumed from checkpoint" in log and log.count("skipped (finished") == 3, log
    assert json.loads((cut / "config.json").read_text())["sessions"][-1]["resumed_from_update"] == cut_at
    assert (json.loads((cut / "summary.json").read_text())["env_steps"]
            == json.loads((done / "cells" / "a2c_wavelet_s0" / "summary.json").read_text())["env_steps"])
    # again: nothing new; from another sweep's folder, a folder with no sweep, or --out itself: clear errors
    assert sweep.main([*E2E_ARGS, "--out", str(out), "--merge-from", str(src), "--no-figures"]) == 0
    assert "nothing new" in capsys.readouterr().out
    cfg = json.loads((src / "config.json").read_text())
    cfg["settings"]["timesteps"] += 16
    (src / "config.json").write_text(json.dumps(cfg))
    for bad, msg in ((src, "holds a different sweep"), (tmp_path / "none", "holds no sweep"), (out, "is --out itself")):
        assert sweep.main([*E2E_ARGS, "--out", str(out), "--merge-from", str(bad)]) == 2
        assert msg in capsys.readouterr().err
    assert not (out / sweep.LOCK_FILE).exists()


def test_a_running_sweep_holds_its_folder(tmp_path, capsys):
    out = tmp_path / "sw"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / sweep.LOCK_FILE).write_text(str(holder.pid))
        assert sweep.main(["--preset", "smoke", "--algos", "ppo", "--preprocess", "raw", "--out", str(out)]) == 2
        assert f"another sweep (pid {holder.pid}) is running" in capsys.readouterr().err
        assert not (out / "config.json").exists()
    finally:
        holder.kill()
        holder.wait()
    assert not run_io.pid_alive(holder.pid)  # a killed sweep's stale lock is taken over (end-to-end test)
