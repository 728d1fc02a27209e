"""Evaluation rollouts of a learned policy in its MJX env, and the numbers summary.json keeps.

Every method's policies come from `methods.Method.policies(result)`; the evaluator compiles
them once, all variants, seeds and episodes in one jitted program (a vmap over variants and
seeds of a vmapped rollout; `make_evaluator`), with the parameters and the observation
normaliser as inputs: evaluations during training pass the spec's normaliser, the final one the
fitted result's own.
Actions are clipped to the range of the demonstrated actions (the PPO experts act in [-1, 1]).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax.data import Demonstrations
from spffo_jax.training.result import FitResult


def over_seeds(values) -> dict:
    """{'mean', 'std', 'per_seed'} of one number per seed, as summary.json stores them."""
    values = np.asarray(values, dtype=float)
    return {"mean": float(values.mean()), "std": float(values.std()), "per_seed": values.tolist()}


def normalized_score(returns, expert_return: float, random_return: float) -> np.ndarray:
    """(R - R_random) / (R_expert - R_random) of each return: Table 2's normalised score."""
    return (np.asarray(returns, dtype=float) - random_return) / (expert_return - random_return)


def action_range(ds: Demonstrations) -> tuple[jax.Array, jax.Array]:
    return (jnp.asarray(ds.act[ds.mask].min(0), jnp.float32), jnp.asarray(ds.act[ds.mask].max(0), jnp.float32))


def clipped(policy_fn, low, high):
    """policy_fn with its actions clipped to [low, high]."""
    def fn(params, carry, obs, key):
        action, carry = policy_fn(params, carry, obs, key)
        return jnp.clip(action, low, high), carry

    return fn


def make_evaluator(env, method, spec: FitResult, ds: Demonstrations, episodes: int, horizon: int, seed: int,
                   trajectories: bool = False):
    """evaluate(params [S, ...], normalizer) -> {variant: rollout} for every variant of `method`.

    One jitted program. Each rollout is `envs.Rollout` with fields [S, E, ...] (returns [S, E];
    with `trajectories`, obs [S, E, T, ds] and mask too, for the fidelity metrics).

    Variants whose carries start alike (SPFFO's three do) step in one batch: a vmap over the
    variant index of a `lax.switch` over their policies, so the env steps V x S x E episodes in
    one scan instead of V scans one after another. On a GPU a step's cost hardly depends on the
    batch, so this divides the evaluation's wall time by about V. Every variant sees the same
    episodes (one key), as before.
    """
    import envs

    low, high = action_range(ds)
    key = jax.random.PRNGKey(seed)
    outside = method.policies(spec)  # built once here for the names and the start carries
    names = list(outside)
    batched = len(names) > 1 and _same_start([init for init, _ in outside.values()])

    def one(fn, init_carry, p):
        r = envs.rollout(env, fn, p, key, episodes, horizon, init_carry=init_carry, return_trajectory=trajectories)
        return r if trajectories else r.returns

    @jax.jit
    def run(params, normalizer):
        policies = method.policies(spec._replace(normalizer=normalizer))
        fns = [clipped(policy, low, high) for _, policy in policies.values()]
        if not batched:
            return {name: jax.vmap(lambda p, fn=fn, init=init: one(fn, init, p))(params)
                    for name, fn, (init, _) in zip(names, fns, policies.values())}

        def switched(p, carry, obs, k):
            variant, p = p
            return jax.lax.switch(variant, fns, p, carry, obs, k)

        init = policies[names[0]][0]
        over_seeds = jax.vmap(lambda v, p: one(switched, init, (v, p)), in_axes=(None, 0))
        out = jax.vmap(over_seeds, in_axes=(0, None))(jnp.arange(len(names)), params)
        return {name: jax.tree.map(lambda x, i=i: x[i], out) for i, name in enumerate(names)}

    return run


def _same_start(inits) -> bool:
    """True when every variant's initial carry has the same structure, shapes and values."""
    carries = [jax.tree.map(np.asarray, init() if init is not None else ()) for init in inits]
    first = jax.tree.structure(carries[0])
    return all(jax.tree.structure(c) == first and all(
        a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(c), jax.tree.leaves(carries[0]))) for c in carries[1:])


def gait_report(env, policy, params, ds: Demonstrations, out: Path, label: str, episodes: int, steps: int,
                variant: str = "deterministic", log=None) -> dict:
    """The biped's walking numbers for one evaluation variant of every seed (one program per seed):
    fall-free fraction, forward speed against the expert's, Table 1 fraction; fig4_biped_walk.png
    (fig4_biped_walk_<variant>.png for other variants: filmstrip and gait plots of seed 0's first
    episode) and, for the deterministic one, biped_walk.gif (its first 8 s).

    Speed is one definition throughout: the mean forward velocity of the pelvis in its own frame
    (obs[4]), of the demos' valid steps for the expert and of the recorded steps for the policy
    (biped_gait.summarize).
    """
    import time

    from envs import biped_gait

    init_carry, policy_fn = policy
    expert_speed = float(np.asarray(ds.obs[..., 4], np.float32)[ds.mask].mean())
    # One seed per program: all seeds in one (5 x 64 episodes) hung on the 2-core CPU, every
    # thread idle, while the one-seed programs run; the episodes' keys are the same either way.
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    low, high = action_range(ds)
    recorder = biped_gait.make_recorder(env, clipped(policy_fn, low, high), init_carry, episodes, steps)
    recs = []
    for i in range(num_seeds):
        t0 = time.time()
        recs.append(recorder(jax.tree.map(lambda x, i=i: x[i], params), jax.random.PRNGKey(777)))
        if log:
            log(f"gait report ({variant}): seed {i + 1}/{num_seeds}, {episodes} episodes of {steps} steps "
                f"in {time.time() - t0:.0f} s")
    per_seed = [biped_gait.summarize(rec, expert_speed) for rec in recs]
    figure = "fig4_biped_walk.png" if variant == "deterministic" else f"fig4_biped_walk_{variant}.png"
    biped_gait.plot(recs[0], str(out / figure), title=f"{label} on the biped: seed 0, episode 0 ({variant} policy, MJX)",
                    reference_speed=expert_speed)
    if variant == "deterministic":  # the walk as an animation (stick figures: no GL needed)
        from envs import biped_render

        alive = int(recs[0]["alive"][0].sum())
        biped_render.save_gif(recs[0]["qpos"][0, :alive], str(out / "biped_walk.gif"), title=label)
        video = _rendered_walk(recs[0]["qpos"][0, :alive], out, log)
    keys = ("fall_free_fraction", "mean_speed_ratio", "table1_within_fraction", "torque_demand_within_fraction",
            "mean_steps_alive", "mean_speed")
    report = {k: over_seeds([r[k] for r in per_seed]) for k in keys}
    report.update(expert_speed=expert_speed, episodes_per_seed=episodes, seconds=steps * biped_gait.DT, variant=variant)
    if variant == "deterministic":
        report["rendered"] = video
    return report


def _rendered_walk(qpos: np.ndarray, out: Path, log=None) -> dict:
    """biped_walk.mp4 (biped_walk_rendered.gif without an encoder; biped_walk.gif is the stick
    figures') and biped_walk_rendered.png, MuJoCo's rendered
    frames of seed 0's first episode, where the process has offscreen GL (MUJOCO_GL); else, or
    if rendering fails, the reason, and the stick figures stand alone."""
    from envs import biped_render

    if biped_render.gl_backend() is None:
        why = "no offscreen GL (start with MUJOCO_GL=egl or MUJOCO_GL=osmesa to render the walk)"
    else:
        try:
            video = biped_render.save_video(qpos, str(out / "biped_walk.mp4"), str(out / "biped_walk_rendered.gif"))
            strip = biped_render.save_rendered_filmstrip(qpos, str(out / "biped_walk_rendered.png"))
            if log:
                log(f"rendered walk ({biped_render.gl_backend()}): {Path(video).name}, {Path(strip).name}")
            return {"video": Path(video).name, "filmstrip": Path(strip).name, "gl": biped_render.gl_backend()}
        except Exception as e:  # a machine whose GL fails must still finish its run
            why = f"rendering failed with MUJOCO_GL={biped_render.gl_backend()}: {type(e).__name__}: {e}"
    if log:
        log(f"no rendered walk: {why}")
    return {"video": None, "reason": why}
