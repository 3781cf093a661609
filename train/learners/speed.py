"""The learners' speed keys for `python -m train.bench`: tuning's gradient over forward
pass and memory, the functional environment against the plant, the analytic policy
gradient over the forward pass; each a ratio against a baseline run in the same process.
`all_keys` adds the plant's and the environments' keys."""

from __future__ import annotations

import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

import flexjax as fj
from flexjax.bench import best_time, compiled_memory_mb, fresh_python
from flexjax.bench import run as plant_keys
from flexjax.control import no_control
from flexjax.control.emc import emc_gains
from flexjax.plant import PlantState
from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
from flexjax.randomize import draw_many
from flexjax.rollout import record_cost
from flexjax.tuning import EMCTuning, RobustBatch, make_loss

from ..environments import bench as env_bench
from ..environments import functional as F
from .emc import PROFILES

# --------------------------------------------------------------------------- benchmark


def _bench_problem(horizon_s: float, batch: int, seed: int = 0):
    """The benchmark's robust batch: one paper-circle drive (shared, nominal forcing),
    `batch` plant draws and initial disturbances; EMC with the paper's ratios (22)."""

    params = fj.PlantParams()
    constants = fj.model_constants(params)
    n_rev = max(5, math.ceil(5 * horizon_s))
    motion = fj.sample_motion(
        fj.PaperCircle(n_rev=n_rev, rest=0.0), params.geometry, params.dt, params.substeps
    )
    drive = fj.rigid_drive(motion, constants)
    n_steps = int(round(horizon_s / params.dt))
    drive = jax.tree.map(lambda x: x[:n_steps], drive)
    plants = draw_many(jax.random.key(seed), constants, batch)
    rng = np.random.default_rng(seed)
    q_dot = jnp.asarray(rng.normal(scale=1e-3, size=(batch, *constants.omega.shape)))
    state = PlantState(q=jnp.zeros_like(q_dot), q_dot=q_dot)
    gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)
    robust = RobustBatch(constants=plants, drive=drive, initial_state=state, shared_drive=True)
    return robust, gains


def _grad_over_forward(horizon_s: float, batch: int, checkpoint_every, repeats: int) -> dict:

    robust, gains = _bench_problem(horizon_s, batch)
    parametrisation = EMCTuning()
    params = parametrisation.init(gains)
    loss = make_loss(parametrisation, gains, checkpoint_every=checkpoint_every)
    forward = jax.jit(loss)
    both = jax.jit(jax.value_and_grad(loss))
    compiled = both.lower(params, robust).compile()
    forward(params, robust).block_until_ready()
    jax.block_until_ready(compiled(params, robust))
    t_forward = best_time(forward, params, robust, repeats=repeats)
    t_both = best_time(compiled, params, robust, repeats=repeats)
    mb = compiled_memory_mb(compiled)
    return {"ratio": t_both / t_forward, "forward_s": t_forward, "both_s": t_both, "mem_mb": mb}


def bench_keys(quick: bool = False) -> dict:
    """The benchmark's tuning keys (float64 when x64 is enabled, else float32):

    - `tune_grad_over_forward`: value-and-grad of the batched closed-loop loss
      (`flexjax.tuning.batch_loss`, EMC parametrisation) over its forward time, 1 s
      horizon, batch 256 (64 with `quick`);
    - `tune_grad_over_forward_10s`, `tune_peak_mem_mb`: the same at a 10 s horizon (2 s
      with `quick`), and the memory of that compiled value-and-grad, by the method
      named in `tune_peak_mem_method` (XLA's memory analysis); without `quick` also
      `tune_peak_rss_mb`, the peak RSS of a fresh subprocess running it once.

    The batch: 256 plant draws (MODEL.md §5's spread) with random initial
    modal velocities, on one shared paper-circle drive; `checkpoint_every` = 50, the
    tuner's default. Best of 3 (1 with `quick`), both timings in this process.
    """
    batch = 64 if quick else 256
    repeats = 1 if quick else 3
    long_s = 2.0 if quick else 10.0
    checkpoint = PROFILES["default"].checkpoint_every
    short = _grad_over_forward(1.0, batch, checkpoint, repeats)
    long = _grad_over_forward(long_s, batch, checkpoint, repeats)
    rss = None if quick else _peak_rss_subprocess(long_s, batch, checkpoint)
    return {
        "tune_grad_over_forward": short["ratio"],
        "tune_forward_s": short["forward_s"],
        "tune_value_and_grad_s": short["both_s"],
        "tune_grad_over_forward_10s": long["ratio"],
        "tune_forward_10s_s": long["forward_s"],
        "tune_value_and_grad_10s_s": long["both_s"],
        "tune_peak_mem_mb": long["mem_mb"],
        "tune_peak_mem_method": (
            "XLA memory analysis of the compiled value-and-grad "
            "(jax.jit(f).lower(...).compile().memory_analysis(): arguments + outputs + "
            "temporaries − aliased)"
        ),
        "tune_peak_rss_mb": rss,
        "tune_peak_rss_method": (
            None
            if rss is None
            else "peak RSS of a fresh Python subprocess that builds the batch and runs one "
            "value-and-grad (includes the interpreter and JAX runtime)"
        ),
        "tune_batch_size": batch,
        "tune_long_horizon_s": long_s,
        "tune_checkpoint_every": checkpoint,
        "tune_dtype": str(jnp.result_type(float)),
    }


def _peak_rss_subprocess(horizon_s: float, batch: int, checkpoint_every) -> float:
    """Peak resident memory (MB) of a fresh Python that runs one value-and-grad."""
    x64 = bool(jax.config.jax_enable_x64)
    code = (
        f"import jax, resource; jax.config.update('jax_enable_x64', {x64})\n"
        f"from {__name__} import _bench_problem\n"
        "from flexjax.tuning import EMCTuning, make_loss\n"
        f"robust, gains = _bench_problem({horizon_s!r}, {batch!r})\n"
        "p = EMCTuning(); x = p.init(gains)\n"
        f"f = jax.jit(jax.value_and_grad(make_loss(p, gains, checkpoint_every={checkpoint_every!r})))\n"
        "jax.block_until_ready(f(x, robust))\n"
        # VmHWM, not ru_maxrss: Linux carries ru_maxrss across exec, so a child of a large
        # process (a long pytest run) would report its parent's peak.
        "import os, re\n"
        "status = open('/proc/self/status').read() if os.path.exists('/proc/self/status') else ''\n"
        "hwm = re.search(r'VmHWM:\\s+(\\d+) kB', status)\n"
        "print(int(hwm.group(1)) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )

    return float(fresh_python(code, "memory subprocess"))


APG_BATCH = 256


FUNCTIONAL_ENVS = 1024


def functional_env_keys(quick: bool = False) -> dict:
    """`envs.functional.step` vmapped over `FUNCTIONAL_ENVS` environments of the default
    FlexPPM-v1 episode (the paper circle, 1301 steps of 10 plant steps) inside one jitted
    `lax.scan`, as a JAX-native learner runs it, zero actions; and the plant alone on the
    same episodes: `flexjax.rollout_batch` of no control at the same batch, dtype and
    noise (none), recording the same period cost. `functional_env_vs_plant` is the ratio
    of their plant steps per second (the best of `repeats` runs each, interleaved)."""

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


def all_keys(quick: bool = False) -> dict:
    """Every key (see the module docstring)."""

    report = plant_keys(quick=quick)
    print("tuning keys ...", file=sys.stderr, flush=True)
    report.update(bench_keys(quick=quick))
    print("environment keys ...", file=sys.stderr, flush=True)
    report.update(env_bench.bench_keys(quick=quick))
    report.update(functional_env_keys(quick=quick))
    print("learner keys ...", file=sys.stderr, flush=True)
    report.update(apg_keys(quick=quick))
    return report
