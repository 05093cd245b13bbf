"""experiments.figures on synthetic records (no training): the acceleration figures' titles say what they show."""

from __future__ import annotations

import numpy as np

from experiments import figures


def _record(steps: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"acc": rng.normal(size=(steps, 128, 3)), "active": np.ones(steps), "gait": np.zeros((steps, 6)),
            "success": np.array(False), "fell": np.array(True), "episode_return": np.array(-5.0)}


def test_acc_figure_titles_name_what_is_missing(tmp_path, monkeypatch):
    titles: dict[str, list[str]] = {}

    def keep_titles(fig, path):
        titles[path.name] = [fig.get_suptitle()] + [ax.get_title() for ax in fig.axes if ax.get_title()]
        figures.plt.close(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep_titles)
    before = _record(4, 0)
    trained = [{"algo": "ppo", "preprocess": "wavelet", "seed": 0, "rec": _record(3, 1)}]
    paths = figures.acc_figures(tmp_path, before, trained, ["raw", "wavelet"])
    assert [p.name for p in paths] == ["acc_raw.png", "acc_wavelet.png"]
    raw, wavelet = titles["acc_raw.png"], titles["acc_wavelet.png"]
    assert "no trained cell with this preprocessing yet" in raw[0] and len(raw) == 2  # before only
    assert "no trained cell" not in wavelet[0] and len(wavelet) == 3
    assert wavelet[2].startswith("After training: PPO + Wavelet (seed 0)\nfell, return -5.0")
    std = np.std(before["acc"].reshape(-1, 3), axis=0)
    assert f"std x/y/z = {std[0]:.2f} / {std[1]:.2f} / {std[2]:.2f}" in raw[1]


def test_acc_std_figure_draws_a_whisker_only_where_there_is_a_ci(tmp_path, monkeypatch):
    whiskers: list[np.ndarray] = []
    labels: list[str] = []

    def keep_whiskers(fig, path):
        ax = fig.axes[0]
        whiskers.extend(np.asarray(seg) for coll in ax.collections for seg in coll.get_segments())
        labels.extend(t.get_text() for t in ax.texts)
        figures.plt.close(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep_whiskers)
    rows = [{"algo": "ppo", "preprocess": "raw", "seed": s, "acc_std_avg": v} for s, v in enumerate((2.0, 2.4, 2.2))]
    rows.append({"algo": "ppo", "preprocess": "wavelet", "seed": 0, "acc_std_avg": 3.0})
    figures.acc_std_figure(tmp_path, rows, None)
    assert len(whiskers) == 1  # raw's three seeds; wavelet's one seed has no CI and so no whisker
    ci = figures.claims.Estimate.of([2.0, 2.4, 2.2]).halfwidth
    (lo, hi) = sorted(whiskers[0][:, 1])
    assert np.isclose(lo, 2.2 - ci) and np.isclose(hi, 2.2 + ci)
    assert sorted(labels) == ["n=1", "n=3"]
