"""Why A2C does not move: one A2C update on a real OP3 rollout batch, taken apart, against PPO's first update.

Collects ``[B, T]`` transitions with the fresh policy of a training run (`op3mjx.algos.loop`'s initialisation
for `--seed`, the observation normaliser updated on everything collected, `--warmup` unrolls first so that
episodes are spread over their length and falls are in the batch), then measures, per setting:

* the global gradient norms of the three A2C loss terms, each times its coefficient: policy
  ``-mean(log pi A)`` (policy params), value ``vf_loss_coefficient * MSE`` (value params), entropy
  ``-entropy_cost * H`` (policy params); the clip factor ``min(1, max_grad_norm / |g|)`` each network's
  gradient is scaled by;
* the share of policy parameters whose RMSprop step is eps-limited, i.e. ``lr g / sqrt(eps)`` with the
  clipped ``g`` instead of ~``lr`` per step: at the first step (``(1 - decay) g^2 < eps``, mean square
  started at 0) and once the mean square has settled at ``g^2`` (``g^2 < eps``);
* what one update does to the policy on the batch: the parameter change (L2, and relative to the
  parameters), the mean |change| of the deterministic action tanh(loc), the mean exact
  KL(old || new) of the pre-tanh Gaussians (nats per state), the mean change of log pi(u|s) of the
  batch's actions, and the advantage-weighted change ``mean(delta log pi * A_normalised)`` (> 0: the
  step went uphill);
* the same for PPO's first update (Table 2: 4 epochs x 4 minibatches of Adam) on the same batch;
* for RMSprop's warm-up, `--steps` successive A2C updates on the same batch (KL of each step; later steps
  also overfit the one batch);
* the expected policy and value gradient norms at the GPU runs' batch sizes, from the spread of the
  batch's env groups (`gradients_at_scale`);
* with `--train-updates N`, N updates of real A2C training (`op3mjx.algos.loop`, the same seed and envs) per
  setting of `TRAIN_SETTINGS`: per update the losses, each network's gradient norm, the step's KL and
  the training episodes' return;
* with `--probe-seeds N`, the same two settings trained on the PointMass probe with the OP3 networks,
  rewards x1 and x50 (`probe_curves`).

    python -m experiments.a2c_diagnosis --num-envs 128 --terrain paper_x4 --batch /tmp/a2c_batch.pkl \\
        --out results/a2c_diagnosis/paper_x4_raw_128.json [--train-updates 30]

``--batch`` caches the collected batch (collected and written if the file is missing); the env's compile
and rollouts take minutes on a CPU, the measurements seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from op3mjx import env as env_lib
from op3mjx import networks as networks_lib
from op3mjx.algos import a2c, ppo, trpo
from op3mjx.algos import loop


@dataclasses.dataclass(frozen=True)
class Batch:
    """One rollout batch and the learner state it was collected with (numpy trees)."""
    data: object              # brax Transition, leaves [B, T, ...]
    params: object            # PPONetworkParams (policy, value) of the fresh networks
    normalizer_params: object  # running statistics after every collected observation
    env_config: dict          # the EnvConfig, as a dict (for the report)


def collect_batch(env_config: env_lib.EnvConfig, num_envs: int, unroll_length: int, warmup: int,
                  seed: int) -> Batch:
    """`warmup` + 1 unrolls of `unroll_length` steps in `num_envs` envs with the fresh policy of a training
    run with `seed` (the loop's key split); the last unroll is the batch."""
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import losses as ppo_losses
    from brax.training.agents.ppo import networks as ppo_networks
    from op3mjx.brax_env import training_env

    environment = env_lib.OP3Env(env_config)
    env = loop.wrap_for_training(training_env(environment), episode_length=env_config.episode_steps)
    key_policy, key_value, key_env, _, key_roll = jax.random.split(jax.random.PRNGKey(seed), 5)
    networks = networks_lib.build_networks(networks_lib.NetworkConfig(), environment.observation_size,
                                           environment.action_size)
    params = ppo_losses.PPONetworkParams(policy=networks.policy_network.init(key_policy),
                                         value=networks.value_network.init(key_value))
    normalizer = running_statistics.init_state(
        specs.Array((environment.observation_size,), jnp.dtype("float32")))
    make_policy = ppo_networks.make_inference_fn(networks)

    @jax.jit
    def unroll(env_state, normalizer, key):
        policy = make_policy((normalizer, params.policy, params.value))
        env_state, data, _ = loop.rollout(env, env_state, policy, key, unroll_length)
        return env_state, data, running_statistics.update(normalizer, data.observation)

    env_state = jax.jit(env.reset)(jax.random.split(key_env, num_envs))
    for key in jax.random.split(key_roll, warmup + 1):
        env_state, data, normalizer = unroll(env_state, normalizer, key)
    return Batch(*jax.device_get((data, params, normalizer)), dataclasses.asdict(env_config))


# ------------------------------------------------------------------------------------- measurements ---

def _norm(tree) -> float:
    return float(optax.tree_utils.tree_norm(tree))


def term_gradients(config: a2c.A2CConfig, networks, params, normalizer, data, key):
    """{'policy', 'value', 'entropy'}: the gradient of each A2C loss term times its coefficient (trees
    shaped like ``params.policy`` or ``params.value``): the policy loss reaches only the policy params,
    the value loss only the value params (advantages and targets are stop-gradient)."""
    def grads(cfg):
        return jax.grad(lambda p: a2c.a2c_loss(p, normalizer, data, key, networks, cfg)[0])(params)

    pg = grads(dataclasses.replace(config, vf_loss_coefficient=0.0, entropy_cost=0.0))
    full = grads(config)
    return {"policy": pg.policy, "value": full.value,
            "entropy": jax.tree_util.tree_map(lambda f, p: f - p, full.policy, pg.policy)}


def normalised_advantages(config: a2c.A2CConfig, networks, params, normalizer, data) -> jax.Array:
    """[B, T] advantages of the A2C loss (its returns, `config`'s reward scaling), normalised to mean 0,
    std 1: the weights of the uphill measure, the same for every update compared."""
    from op3mjx.algos import returns as returns_lib
    value = lambda obs: networks.value_network.apply(normalizer, params.value, obs)  # noqa: E731
    truncation = data.extras["state_extras"]["truncation"]
    t_major = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    _, adv = returns_lib.compute_gae(
        rewards=t_major(data.reward) * config.reward_scaling, values=t_major(value(data.observation)),
        next_values=t_major(value(data.next_observation)),
        terminations=t_major((1.0 - data.discount) * (1.0 - truncation)), truncations=t_major(truncation),
        discount=config.discounting, gae_lambda=config.gae_lambda)
    adv = t_major(adv)
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def policy_change(networks, old, new, normalizer, data, weights) -> dict:
    """What the step old -> new (PPONetworkParams) does to the policy on the batch (module docstring)."""
    dist = networks.parametric_action_distribution

    def on_batch(p):
        logits = networks.policy_network.apply(normalizer, p.policy, data.observation)
        d = dist.create_dist(logits)
        return d.loc, d.scale, dist.log_prob(logits, data.extras["policy_extras"]["raw_action"])

    (loc0, scale0, logp0), (loc1, scale1, logp1) = on_batch(old), on_batch(new)
    delta = jax.tree_util.tree_map(lambda a, b: b - a, old.policy, new.policy)
    dlogp = logp1 - logp0
    return {"policy_step_l2": _norm(delta), "policy_step_rel": _norm(delta) / _norm(old.policy),
            "mean_action_change": float(jnp.mean(jnp.abs(jnp.tanh(loc1) - jnp.tanh(loc0)))),
            "kl": float(jnp.mean(trpo.gaussian_kl(loc0, scale0, loc1, scale1))),
            "logp_change": float(jnp.mean(dlogp)), "uphill": float(jnp.mean(dlogp * weights)),
            "std_change": float(jnp.mean(scale1 - scale0))}


def clip_factors(config: a2c.A2CConfig, g_policy, g_value) -> tuple[float, float]:
    """The factors ``min(1, max_grad_norm / norm)`` the policy's and the value's gradient are scaled by:
    one joint norm, or each network's own with ``clip_per_network``."""
    if config.max_grad_norm is None:
        return 1.0, 1.0
    factor = lambda norm: min(1.0, config.max_grad_norm / max(norm, 1e-30))  # noqa: E731
    if config.clip_per_network:
        return factor(_norm(g_policy)), factor(_norm(g_value))
    joint = factor(float(np.hypot(_norm(g_policy), _norm(g_value))))
    return joint, joint


def a2c_row(config: a2c.A2CConfig, networks, batch: Batch, weights, key) -> dict:
    """Gradient parts, clip factors, eps-limited share and the first update's policy change for `config`."""
    params, normalizer, data = batch.params, batch.normalizer_params, batch.data
    parts = term_gradients(config, networks, params, normalizer, data, key)
    g_policy = jax.tree_util.tree_map(jnp.add, parts["policy"], parts["entropy"])
    clip_policy, clip_value = clip_factors(config, g_policy, parts["value"])
    clipped = jnp.concatenate([jnp.ravel(g) * clip_policy for g in jax.tree_util.tree_leaves(g_policy)])
    first = float(jnp.mean((1.0 - config.rms_decay) * jnp.square(clipped) < config.rms_eps))
    steady = float(jnp.mean(jnp.square(clipped) < config.rms_eps))
    new, _, metrics = jax.jit(lambda p, s: a2c.update(config, networks, p, s, normalizer, data, key))(
        params, a2c.init_opt_state(config, params))
    row = {"|g_policy|": _norm(parts["policy"]), "|g_value| (x coef)": _norm(parts["value"]),
           "|g_entropy| (x coef)": _norm(parts["entropy"]), "v_loss": float(metrics["v_loss"]),
           "clip factor policy": clip_policy, "clip factor value": clip_value,
           "eps-limited share of policy params, 1st step": first,
           "eps-limited share, steady (g^2 < eps)": steady}
    row.update(policy_change(networks, params, new, normalizer, data, weights))
    return row


def gradients_at_scale(config: a2c.A2CConfig, networks, batch: Batch, key, groups: int,
                       num_envs: tuple[int, ...]) -> dict:
    """Expected policy / value gradient norms (terms as in `term_gradients`) at other batch sizes.

    The batch's envs are split into `groups` equal groups with gradients g_i; with their mean g and
    spread s^2 = sum |g_i - g|^2 / (groups - 1), |mu|^2 = |g|^2 - s^2 / groups estimates the squared norm
    of the expected gradient and s^2 * (envs per group) / N the noise at N envs:
    E|g_N| ~ sqrt(|mu|^2 + s^2 * envs per group / N), for each N in `num_envs`."""
    params, normalizer, data = batch.params, batch.normalizer_params, batch.data
    per_group = data.reward.shape[0] // groups
    flat = {"policy": [], "value": []}
    for i in range(groups):
        part = jax.tree_util.tree_map(lambda x: x[i * per_group:(i + 1) * per_group], data)
        g = term_gradients(config, networks, params, normalizer, part, key)
        flat["policy"].append(jax.flatten_util.ravel_pytree(
            jax.tree_util.tree_map(jnp.add, g["policy"], g["entropy"]))[0])
        flat["value"].append(jax.flatten_util.ravel_pytree(g["value"])[0])
    out = {"signal": {}, "noise per group": {}}
    for name, gs in flat.items():
        gs = jnp.stack(gs)
        mean = gs.mean(0)
        spread = float(jnp.sum(jnp.square(gs - mean)) / (groups - 1))
        signal2 = max(float(jnp.sum(jnp.square(mean))) - spread / groups, 0.0)
        out["signal"][name] = float(np.sqrt(signal2))
        out["noise per group"][name] = float(np.sqrt(spread))
        for n in num_envs:
            out.setdefault(f"E|g| at {n} envs", {})[name] = float(np.sqrt(signal2 + spread * per_group / n))
    return out


def a2c_steps(config: a2c.A2CConfig, networks, batch: Batch, weights, key, steps: int) -> list:
    """KL(previous || next) and the relative policy step of `steps` successive A2C updates on one batch."""
    params, normalizer, data = batch.params, batch.normalizer_params, batch.data
    step = jax.jit(lambda p, s: a2c.update(config, networks, p, s, normalizer, data, key))
    opt_state, out = a2c.init_opt_state(config, params), []
    for _ in range(steps):
        new, opt_state, metrics = step(params, opt_state)
        change = policy_change(networks, params, new, normalizer, data, weights)
        out.append({"kl": change["kl"], "policy_step_rel": change["policy_step_rel"],
                    "v_loss": float(metrics["v_loss"])})
        params = new
    return out


def ppo_row(config: ppo.PPOConfig, networks, batch: Batch, weights, key) -> dict:
    """PPO's first update (all its epochs and minibatches) on the batch."""
    params, normalizer, data = batch.params, batch.normalizer_params, batch.data
    new, _, _ = jax.jit(lambda p, s: ppo.update(config, networks, p, s, normalizer, data, key))(
        params, ppo.init_opt_state(config, params))
    return policy_change(networks, params, new, normalizer, data, weights)


def train_curves(env_config: env_lib.EnvConfig, num_envs: int, updates: int, seed: int,
                 overrides: dict) -> list:
    """Per update of an A2C run of `updates` updates (`loop.train`, fresh networks, `seed`): the losses, the
    networks' gradient norms (before clipping), the step's KL and the completed training episodes' mean
    return (NaN in an update without one)."""
    from op3mjx.brax_env import training_env
    config = a2c.A2CConfig(**overrides)
    rows = []

    def progress(_, metrics):
        rows.append({k: float(metrics[f"training/{k}"]) for k in (
            "v_loss", "policy_loss", "entropy", "policy_grad_norm", "value_grad_norm", "policy_kl",
            "episode_sum_reward")})
        rows[-1]["update"] = int(metrics["update_step"])
        if not metrics["training/episodes"]:
            rows[-1]["episode_sum_reward"] = float("nan")

    loop.train(training_env(env_lib.OP3Env(env_config)), updates * num_envs * config.unroll_length,
               num_envs=num_envs, episode_length=env_config.episode_steps, seed=seed, algorithm="a2c",
               config=config, network_factory=networks_lib.network_factory(networks_lib.NetworkConfig()),
               num_evals=updates + 1, run_evals=False, progress_fn=progress)
    return rows


def probe_curves(seeds: tuple[int, ...], reward_scalings: tuple[float, ...], timesteps: int) -> dict:
    """{(setting, reward scaling, seed): training episodes' mean returns at 5 points} of A2C on the PointMass
    probe (`op3mjx.algos.probe`, 32 envs) with the OP3 networks, for the settings of `TRAIN_SETTINGS`;
    a uniformly random policy scores ~ -20, a good one ~ -2."""
    from op3mjx.algos import probe
    factory = networks_lib.network_factory(networks_lib.NetworkConfig())
    out = {}
    for name in TRAIN_SETTINGS:
        for scaling in reward_scalings:
            for seed in seeds:
                _, _, history = probe.train_probe(
                    "a2c", timesteps, seed=seed, num_evals=6, network_factory=factory,
                    **{**SETTINGS[name], "learning_rate": a2c.A2CConfig().learning_rate,
                       "reward_scaling": scaling})
                out[f"{name} | rewards x{scaling:g} | seed {seed}"] = [h[2] for h in history]
    return out


# ------------------------------------------------------------------------------------------- CLI ---

GROUPS = 8  # env groups for the gradient-noise estimate
JOINT = {"clip_per_network": False}  # the clipping before the fix (the grid's and the course recipe's runs)
COURSE = {"reward_scaling": 0.05, "normalize_advantage": True}  # results/course_recipe/a2c_course_s0
SETTINGS = {  # name -> A2CConfig overrides
    "joint clip (grid)": JOINT,
    "joint clip, rms_initial_scale=1": {**JOINT, "rms_initial_scale": 1.0},
    "joint clip, course recipe": {**JOINT, **COURSE},
    "per-network clip (default)": {},
    "per-network clip, course recipe": COURSE,
    "no clipping": {"max_grad_norm": None},
}
SCALE_SETTINGS = ("joint clip (grid)", "joint clip, course recipe")
TRAIN_SETTINGS = ("joint clip (grid)", "per-network clip (default)")
PROBE_TIMESTEPS = 60_000


def diagnose(batch: Batch, settings: dict, steps: int, seed: int) -> dict:
    """Every A2C setting's row, PPO's row and the successive-step table (see module docstring)."""
    obs_size = batch.data.observation.shape[-1]
    action_size = batch.data.action.shape[-1]
    networks = networks_lib.build_networks(networks_lib.NetworkConfig(), obs_size, action_size)
    key = jax.random.PRNGKey(seed)
    weights = normalised_advantages(a2c.A2CConfig(), networks, batch.params, batch.normalizer_params,
                                    batch.data)
    rows = {name: a2c_row(a2c.A2CConfig(**over), networks, batch, weights, key)
            for name, over in settings.items()}
    rows["ppo first update (Table 2)"] = ppo_row(ppo.PPOConfig(), networks, batch, weights, key)
    successive = {name: a2c_steps(a2c.A2CConfig(**over), networks, batch, weights, key, steps)
                  for name, over in settings.items()}
    scale = {name: gradients_at_scale(a2c.A2CConfig(**over), networks, batch, key, GROUPS, (2048, 8192))
             for name, over in settings.items() if name in SCALE_SETTINGS}
    data = batch.data
    return {"batch": {"shape": list(data.reward.shape), "reward_mean": float(np.mean(data.reward)),
                      "reward_min": float(np.min(data.reward)),
                      "terminations": int(np.sum((1 - data.discount) * (1 - data.extras["state_extras"]["truncation"]))),
                      "env": batch.env_config["terrain"], "preprocess": batch.env_config["preprocess"]},
            "rows": rows, "successive_steps": successive, "gradients_at_scale": scale}


def format_table(report: dict) -> str:
    """The rows as a Markdown table (one column per setting) and the successive steps' KL."""
    rows = report["rows"]
    names = list(rows)
    keys = list(dict.fromkeys(k for r in rows.values() for k in r))
    lines = ["| quantity | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join("-" if k not in rows[n] else f"{rows[n][k]:.3g}" for n in names) + " |")
    lines += ["", "KL(previous || next) of successive A2C updates on the batch (nats per state):", ""]
    for name, seq in report["successive_steps"].items():
        lines.append(f"- {name}: " + ", ".join(f"{s['kl']:.2g}" for s in seq)
                     + "  (v_loss " + ", ".join(f"{s['v_loss']:.3g}" for s in seq) + ")")
    lines += ["", "Gradient norms (x coefficient) extrapolated from the batch's env groups:", ""]
    for name, est in report["gradients_at_scale"].items():
        lines.append(f"- {name}: " + "; ".join(
            f"{k} policy {v['policy']:.3g} value {v['value']:.3g}" for k, v in est.items()))
    return "\n".join(lines)


def format_training(training: dict) -> str:
    """One line per setting and quantity, one value per update."""
    lines = [f"\nA2C training, per update ({', '.join(training)}):"]
    for name, rows in training.items():
        for key in ("v_loss", "policy_grad_norm", "value_grad_norm", "policy_kl", "episode_sum_reward"):
            lines.append(f"- {name} {key}: " + ", ".join(f"{r[key]:.3g}" for r in rows))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--terrain", default="paper_x4")
    ap.add_argument("--preprocess", default="raw")
    ap.add_argument("--num-envs", type=int, default=128)
    ap.add_argument("--unroll", type=int, default=a2c.A2CConfig().unroll_length)
    ap.add_argument("--warmup", type=int, default=1, help="unrolls before the measured one")
    ap.add_argument("--steps", type=int, default=8, help="successive A2C updates on the batch")
    ap.add_argument("--train-updates", type=int, default=0, help="real A2C updates per TRAIN_SETTINGS entry")
    ap.add_argument("--probe-seeds", type=int, default=0,
                    help="also train A2C on the PointMass probe with seeds 0..N-1 (rewards x1 and x50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=Path, help="cache of the collected batch (pickle; written if missing)")
    ap.add_argument("--out", type=Path, help="write the report as JSON here")
    a = ap.parse_args(argv)
    if a.num_envs % ppo.PPOConfig().num_minibatches:
        ap.error(f"--num-envs must be divisible by PPO's {ppo.PPOConfig().num_minibatches} minibatches")
    env_config = env_lib.EnvConfig(terrain=a.terrain, preprocess=a.preprocess)
    if a.batch is not None and a.batch.is_file():
        batch = pickle.loads(a.batch.read_bytes())
    else:
        batch = collect_batch(env_config, a.num_envs, a.unroll, a.warmup, a.seed)
        if a.batch is not None:
            a.batch.write_bytes(pickle.dumps(batch))
    report = diagnose(batch, SETTINGS, a.steps, a.seed)
    print(json.dumps(report["batch"]))
    print(format_table(report), flush=True)
    if a.train_updates:
        report["training"] = {name: train_curves(env_config, a.num_envs, a.train_updates, a.seed, SETTINGS[name])
                              for name in TRAIN_SETTINGS}
        print(format_training(report["training"]), flush=True)
    if a.probe_seeds:
        report["probe"] = probe_curves(tuple(range(a.probe_seeds)), (1.0, 50.0), PROBE_TIMESTEPS)
        print(f"\nA2C on the PointMass probe, OP3 networks, training return at {PROBE_TIMESTEPS // 5} env-step "
              "intervals:\n" + "\n".join(f"- {k}: " + ", ".join(f"{r:.2f}" for r in v)
                                         for k, v in report["probe"].items()))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
