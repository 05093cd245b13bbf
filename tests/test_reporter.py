"""op3mjx.reporter: the update diagnostics in metrics.csv come from what each algorithm really reports."""

import math
from types import SimpleNamespace

import pytest

from op3mjx import reporter
from op3mjx.algos import ALGORITHMS, probe

# the columns each algorithm fills (the others stay blank)
FILLED = {"ppo": {"policy_kl", "v_loss"}, "a2c": {"policy_kl", "v_loss", "policy_grad_norm", "value_grad_norm"},
          "trpo": {"policy_kl", "v_loss", "policy_grad_norm"}}


@pytest.mark.parametrize("algo", sorted(FILLED))
def test_each_algorithm_fills_its_update_diagnostics(algo):
    reports = []
    opts = dict(probe.PROBE_COMMON, network_factory=probe.probe_network_factory, **probe.PROBE_HPARAMS[algo])
    per_update = opts["num_envs"] * ALGORITHMS[algo].config_cls(**probe.PROBE_HPARAMS[algo]).unroll_length
    ALGORITHMS[algo].train(probe.PointMass(), 3 * per_update, seed=0, num_evals=3, **opts,
                           progress_fn=lambda steps, metrics: reports.append((steps, dict(metrics))))
    plan = SimpleNamespace(config=SimpleNamespace(algo=algo), steps_per_update=per_update)
    assert reports
    for steps, metrics in reports:
        row = reporter.metrics_row(metrics, steps, plan, session=0, session_time=1.0, sps=None)
        filled = {c for c in reporter.UPDATE_DIAGNOSTICS if row.get(c) is not None}
        assert filled == FILLED[algo], (algo, sorted(metrics))
        assert row["policy_kl"] >= 0 and row["v_loss"] > 0
        assert all(math.isfinite(row[c]) and row[c] >= 0 for c in filled)
