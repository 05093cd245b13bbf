"""What a training run reports as it goes: the rows of metrics.csv (`METRIC_COLUMNS`), TensorBoard scalars
(tb/, step = env steps), a tqdm bar, and the timings of `op3mjx.train.run`'s summary.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

from op3mjx import env as env_lib
from op3mjx import run_io
from op3mjx.run_config import LOOP_ALGOS, Plan
from op3mjx.run_dir import METRICS_FILE, TB_DIR

PHYSICS_STEPS_PER_ENV_STEP = env_lib.WINDOW  # 128 physics steps per gait (env) step

METRIC_COLUMNS = (
    "session", "env_steps", "update_step", "physics_steps", "timestamp", "session_time_s", "steps_per_s",
    "physics_steps_per_s", "source", "episodes", "episode_return", "episode_length", "success_rate",
    "fall_rate", "timeout_rate", "nonfinite_rate", "distance_m", "reward_forward", "reward_lateral",
    "reward_descent", "reward_acc_std", "reward_fall_remaining", "reward_success_bonus",
    "eval_episode_return", "eval_success_rate", "eval_distance_m",
    "policy_kl", "v_loss", "policy_grad_norm", "value_grad_norm",
)
REWARD_TERMS = env_lib.REWARD_TERMS
# the update's diagnostics (mean over the updates since the last report; blank where the algorithm does not
# report one): column -> the loop's metric names that give it, first found wins. policy_kl: KL(before || after)
# of the update (A2C, TRPO: exact, nats per state; PPO: brax's `kl_mean`, the mean over its minibatches);
# v_loss: the value loss; the gradient norms before clipping (A2C: each network's; TRPO: the policy's).
UPDATE_DIAGNOSTICS = {"policy_kl": ("policy_kl", "kl_mean"), "v_loss": ("v_loss",),
                      "policy_grad_norm": ("policy_grad_norm",), "value_grad_norm": ("value_grad_norm",)}


def finite(x: Any) -> float | None:
    """x as a float, None if it is not a finite number."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def training_time_over_sessions(rows: list[dict], session: int, this_session_s: float) -> float:
    """Training time (s, compiles included) of the work a run kept: each earlier session's `session_time_s`
    at its last metrics row kept on resume (what it did after its last checkpoint was redone, so it is not
    counted) plus `this_session_s`, the time of session `session`."""
    earlier: dict[str, float] = {}
    for r in rows:
        t = finite(r.get("session_time_s"))
        if str(r.get("session")) != str(session) and t is not None:
            earlier[str(r["session"])] = max(earlier.get(str(r["session"]), 0.0), t)
    return sum(earlier.values()) + this_session_s


def metrics_row(metrics: dict, env_steps: int, plan: Plan, session: int, session_time: float,
                 sps: float | None) -> dict:
    m = metrics
    row = {"session": session, "env_steps": int(env_steps),
           "update_step": int(m.get("update_step", env_steps // plan.steps_per_update)),
           "physics_steps": int(env_steps) * PHYSICS_STEPS_PER_ENV_STEP, "timestamp": round(time.time(), 3),
           "session_time_s": session_time, "steps_per_s": sps,
           "physics_steps_per_s": None if sps is None else sps * PHYSICS_STEPS_PER_ENV_STEP}
    episodes = finite(m.get("training/episodes"))
    if plan.config.algo in LOOP_ALGOS:  # means over the training episodes that ended since the last report
        row.update(source="train", episodes=episodes or 0.0)
    if plan.config.algo in LOOP_ALGOS and episodes:
        p = "training/episode_"
        row.update(episode_return=finite(m.get(p + "sum_reward")),
                   episode_length=finite(m.get(p + "length")), success_rate=finite(m.get(p + "success")),
                   fall_rate=finite(m.get(p + "fell")), timeout_rate=finite(m.get(p + "timeout")),
                   nonfinite_rate=finite(m.get(p + "nonfinite")), distance_m=finite(m.get(p + "distance")),
                   **{f"reward_{t}": finite(m.get(p + t)) for t in REWARD_TERMS})
    if plan.config.algo in LOOP_ALGOS:
        row.update({column: next((finite(m[f"training/{k}"]) for k in keys if f"training/{k}" in m), None)
                    for column, keys in UPDATE_DIAGNOSTICS.items()})
    if plan.config.algo not in LOOP_ALGOS and "eval/episode_reward" in m:  # ppo_brax: brax's evaluator
        p = "eval/episode_"
        row.update(source="eval", episodes=None, episode_return=finite(m.get(p + "reward")),
                   episode_length=finite(m.get("eval/avg_episode_length")),
                   success_rate=finite(m.get(p + "success")), fall_rate=finite(m.get(p + "fell")),
                   timeout_rate=finite(m.get(p + "timeout")), nonfinite_rate=finite(m.get(p + "nonfinite")),
                   distance_m=finite(m.get(p + "distance")),
                   **{f"reward_{t}": finite(m.get(p + t)) for t in REWARD_TERMS})
    if "eval/episode_reward" in m:  # brax's evaluator (ppo_brax, or --train-eval-envs > 0)
        row.update(eval_episode_return=finite(m["eval/episode_reward"]),
                   eval_success_rate=finite(m.get("eval/episode_success")),
                   eval_distance_m=finite(m.get("eval/episode_distance")))
    return row


_TB_SKIP = ("acc_sum_", "acc_sq_sum_", "acc_count")


class Reporter:
    """progress_fn of the training loop: metrics.csv, TensorBoard, tqdm bar, timings."""

    def __init__(self, plan: Plan, out: Path, session: int, rows: list[dict], start_env_steps: int,
                 t0: float, progress: bool, tb_purge_step: int | None):
        from tensorboardX import SummaryWriter

        self.plan, self.out, self.session, self.rows = plan, out, session, rows
        self.start_env_steps, self.t0 = start_env_steps, t0
        self.calls: list[tuple[float, int]] = []  # (time, env steps) of reports after training started
        self.last_env_steps = start_env_steps
        self.tb = SummaryWriter(logdir=str(out / TB_DIR), purge_step=tb_purge_step, flush_secs=30)
        self.bar = None
        if progress:
            from tqdm import tqdm
            c = plan.config
            self.bar = tqdm(total=plan.planned_env_steps, initial=start_env_steps, unit="step", unit_scale=True,
                            desc=f"{c.algo}/{c.preprocess}/{c.terrain}", dynamic_ncols=True, file=sys.stderr,
                            smoothing=0.3)
            self.bar.set_postfix_str("compiling...")

    def __call__(self, env_steps: int, metrics: dict) -> None:
        now, env_steps = time.time(), int(env_steps)
        sps = finite(metrics.get("training/sps"))
        if sps is None and self.calls and env_steps > self.calls[-1][1]:
            sps = (env_steps - self.calls[-1][1]) / max(now - self.calls[-1][0], 1e-9)
        if env_steps > self.start_env_steps:
            self.calls.append((now, env_steps))
        row = metrics_row(metrics, env_steps, self.plan, self.session, now - self.t0, sps)
        self.rows.append(row)
        run_io.write_csv(self.out / METRICS_FILE, METRIC_COLUMNS, self.rows)
        for k, v in metrics.items():
            x = finite(v)
            if x is not None and not any(s in k for s in _TB_SKIP) and not isinstance(v, bool):
                self.tb.add_scalar(k, x, env_steps)
        for k in ("episode_return", "success_rate", "distance_m", "physics_steps_per_s"):
            if row.get(k) is not None:
                self.tb.add_scalar(f"run/{k}", row[k], env_steps)
        self.tb.flush()
        if self.bar is not None:
            self.bar.update(max(env_steps - self.last_env_steps, 0))
            ret = row.get("episode_return")
            self.bar.set_postfix_str(f"sps={sps or 0:,.0f} return={'-' if ret is None else f'{ret:.2f}'}")
        self.last_env_steps = max(self.last_env_steps, env_steps)

    def timings(self) -> dict:
        """Time to the first report after training started, steady throughput after it, compile estimate."""
        out = {"time_to_first_progress_s": None, "env_steps_per_s_steady": None, "compile_time_s": None}
        if not self.calls:
            return out
        (t1, s1), (tn, sn) = self.calls[0], self.calls[-1]
        out["time_to_first_progress_s"] = t1 - self.t0
        if len(self.calls) > 1 and tn > t1:
            steady = (sn - s1) / (tn - t1)
            out["env_steps_per_s_steady"] = steady
            out["compile_time_s"] = max((t1 - self.t0) - (s1 - self.start_env_steps) / steady, 0.0)
        return out

    def close(self):
        if self.bar is not None:
            self.bar.close()
        self.tb.close()


# ----------------------------------------------------------------------------------- run ---


def write_final_tb(out: Path, eval_summary: dict, env_steps: int) -> None:
    """The final evaluation's numbers as TensorBoard scalars `final_eval/<key>` at `env_steps`."""
    from tensorboardX import SummaryWriter
    w = SummaryWriter(logdir=str(out / TB_DIR))
    for k, v in eval_summary.items():
        if finite(v) is not None:
            w.add_scalar(f"final_eval/{k}", float(v), env_steps)
    w.close()
