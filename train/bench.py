"""Every speed key of the project: `python -m train.bench --json [--quick] [--float32]`.

One JSON object with

- the plant's keys (`flexjax.bench.run`: rollout throughput on one and two devices, the
  NumPy and SciPy baselines, gradients), `plant_steps_per_s` the headline;
- the tuning keys (`train.tune.bench_keys`: `tune_grad_over_forward` and its memory);
- the environment keys (`envs.bench.bench_keys`: the single env against Pendulum-v1, the
  native vector env, and `functional_env_steps_per_s` with its ratio to the plant,
  `functional_env_vs_plant`);
- the learners' keys (`apg_grad_over_forward`: value and gradient of a whole episode's
  return with respect to a linear policy, at batch 256, over the forward pass).

Each ratio is taken between two timings in this process (the machines are shared and
noisy); `docs/performance.md` says how each key is measured and lists the latest figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.bench import best_time, compiled_memory_mb

__all__ = ["apg_keys", "functional_env_keys", "main", "run"]

APG_BATCH = 256


FUNCTIONAL_ENVS = 1024


def functional_env_keys(quick: bool = False) -> dict:
    """`envs.functional.step` vmapped over `FUNCTIONAL_ENVS` environments of the default
    FlexPPM-v1 episode (the paper circle, 1301 steps of 10 plant steps) inside one jitted
    `lax.scan`, as a JAX-native learner runs it, zero actions; and the plant alone on the
    same episodes: `flexjax.rollout_batch` of no control at the same batch, dtype and
    noise (none), recording the same period cost. `functional_env_vs_plant` is the ratio
    of their plant steps per second (the best of `repeats` runs each, interleaved)."""
    import flexjax as fj
    from envs import functional as F
    from flexjax.control import no_control
    from flexjax.rollout import record_cost

    batch = 256 if quick else FUNCTIONAL_ENVS
    config = F.EnvConfig()
    params, trajectories = config.build()
    plant = config.plant_params()
    constants = fj.model_constants(plant)
    motion = fj.sample_motion(trajectories[0], plant.geometry, plant.dt, plant.substeps)
    drive = fj.rigid_drive(motion, constants)
    rest = fj.PlantState(q=jnp.zeros((batch, 3, 5)), q_dot=jnp.zeros((batch, 3, 5)))

    @jax.jit
    def plant_run(state0):
        result = fj.rollout_batch(
            constants, drive, no_control, None, None, state0, record_cost,
            weights=params.weights,
        )  # fmt: skip
        return jnp.sum(result.recorded, axis=-1)

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    actions = jnp.zeros((batch, params.n_actions), jnp.float32)

    @jax.jit
    def env_run(keys):
        _, states = jax.vmap(F.reset, in_axes=(0, None))(keys, params)

        def body(states, _):
            step_keys = jax.vmap(jax.random.fold_in)(states.key, states.step + 1)
            step = jax.vmap(F.step, in_axes=(0, 0, 0, None))
            _, states, reward, _, _, _ = step(step_keys, states, actions, params)
            return states, reward

        _, rewards = jax.lax.scan(body, states, None, length=params.n_steps)
        return -jnp.sum(rewards, axis=0)

    jax.block_until_ready(plant_run(rest))
    jax.block_until_ready(env_run(keys))
    t_plant = t_env = math.inf
    for _ in range(1 if quick else 3):
        t_plant = min(t_plant, best_time(plant_run, rest, repeats=1))
        t_env = min(t_env, best_time(env_run, keys, repeats=1))
    plant_steps = batch * params.n_steps * plant.substeps
    return {
        "functional_env_steps_per_s": batch * params.n_steps / t_env,
        "functional_env_plant_steps_per_s": plant_steps / t_env,
        "functional_plant_steps_per_s": plant_steps / t_plant,
        "functional_env_vs_plant": t_plant / t_env,
        "functional_env_num_envs": batch,
    }


def apg_keys(quick: bool = False) -> dict:
    """Analytic policy gradient through the environment: the mean return of `APG_BATCH`
    episodes of the default FlexPPM-v1 episode (the paper circle, 1301 steps) under the
    linear policy a = W obs + b (clipped to [−1, 1] by the env), differentiated with
    respect to (W, b) by `jax.value_and_grad` of one jitted `lax.scan` of the vmapped
    `envs.functional.step` (no rematerialisation: `apg_mem_mb` is its memory by XLA's
    memory analysis); the key is its time over the forward pass's."""
    from envs import functional as F

    batch = 32 if quick else APG_BATCH
    params, _ = F.EnvConfig().build()
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    rng = np.random.default_rng(0)
    policy = {
        "weight": jnp.asarray(rng.normal(scale=1e-3, size=(params.n_actions, params.n_obs))),
        "bias": jnp.zeros(params.n_actions),
    }

    def episode_return(policy, keys):
        obs, states = jax.vmap(F.reset, in_axes=(0, None))(keys, params)

        def body(carry, _):
            obs, states = carry
            actions = obs.astype(policy["weight"].dtype) @ policy["weight"].T + policy["bias"]

            def one(state, action):
                key = jax.random.fold_in(state.key, state.step + 1)
                return F.step(key, state, action, params)

            obs, states, reward, _, _, _ = jax.vmap(one)(states, actions)
            return (obs, states), reward

        _, rewards = jax.lax.scan(body, (obs, states), None, length=params.n_steps)
        return jnp.mean(jnp.sum(rewards, axis=0))

    forward = jax.jit(episode_return)
    both = jax.jit(jax.value_and_grad(episode_return)).lower(policy, keys).compile()
    jax.block_until_ready(forward(policy, keys))
    jax.block_until_ready(both(policy, keys))
    repeats = 1 if quick else 3
    t_forward = best_time(forward, policy, keys, repeats=repeats)
    t_both = best_time(both, policy, keys, repeats=repeats)
    return {
        "apg_grad_over_forward": t_both / t_forward,
        "apg_forward_s": t_forward,
        "apg_value_and_grad_s": t_both,
        "apg_batch_size": batch,
        "apg_episode_steps": params.n_steps,
        "apg_mem_mb": compiled_memory_mb(both),
    }


def run(quick: bool = False) -> dict:
    """Every key (see the module docstring)."""
    from flexjax.bench import run as plant_keys

    report = plant_keys(quick=quick)
    try:
        from envs.bench import bench_keys as env_keys
        from train.tune import bench_keys as tune_keys
    except ImportError as error:  # an extra is missing: the plant's keys still stand
        report["skipped"]["train.bench"] = f"not importable ({error}); pip install 'flexjax[all]'"
        return report
    print("tuning keys ...", file=sys.stderr, flush=True)
    report.update(tune_keys(quick=quick))
    print("environment keys ...", file=sys.stderr, flush=True)
    report.update(env_keys(quick=quick))
    report.update(functional_env_keys(quick=quick))
    print("learner keys ...", file=sys.stderr, flush=True)
    report.update(apg_keys(quick=quick))
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m train.bench", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--json", action="store_true", help="print the JSON object (the default)")
    parser.add_argument("--quick", action="store_true", help="smaller batches and repeats (CI)")
    parser.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    args = parser.parse_args(argv)
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", not args.float32)
    report = run(quick=args.quick)
    clean = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in report.items()
    }
    print(json.dumps(clean, indent=1))


if __name__ == "__main__":
    main()
