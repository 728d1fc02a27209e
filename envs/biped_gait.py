"""Gait measurements of any policy in the MJX biped: falls, forward speed, Table 1 ranges.

    rec = record(env, policy_fn, init_carry, params, key, episodes, steps)   # arrays [E, steps, ...]
    summary = summarize(rec, reference_speed)
    plot(rec, path, episode=0)

Used for the expert (experiments/biped_walk.py) and for learned policies (spffo_jax.pipeline.experiment
on the biped), so both are measured by the same code. A policy is
`policy_fn(params, carry, obs, key) -> (action, carry)` as in envs/rollout.py; when the carry
has an `option` field (SPFFO, PFFO) it is recorded too. After a fall an episode is frozen and
its later steps are not counted (`alive`).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import biped as B

DT = 0.02
FILMSTRIP_FRAMES = 9  # stick figures atop the gait plots
# Table 1: torque per joint, contact force normal [0, 400] N and tangential |f| <= 100 N,
# foot position relative to the hip |x| <= 0.3, |y| <= 0.15, z in [-0.67, -0.59] m.
T1 = dict(tau=B.TORQUE_LIMIT, fz=(0.0, 400.0), fxy=100.0, x=0.3, y=0.15, z=(-0.67, -0.59))


def table1_ok(torque, force, foot_pos):
    """[...] bool: every Table 1 quantity of the step within range. Shapes [..., 10], [..., 2, 3] x 2."""
    ok = np.all(np.abs(torque) <= T1["tau"] + 1e-6, axis=-1)
    ok &= np.all((force[..., 2] >= T1["fz"][0] - 1e-6) & (force[..., 2] <= T1["fz"][1]), axis=-1)
    ok &= np.all(np.abs(force[..., :2]) <= T1["fxy"], axis=(-2, -1))
    ok &= np.all(np.abs(foot_pos[..., 0]) <= T1["x"], axis=-1)
    ok &= np.all(np.abs(foot_pos[..., 1]) <= T1["y"], axis=-1)
    ok &= np.all((foot_pos[..., 2] >= T1["z"][0]) & (foot_pos[..., 2] <= T1["z"][1]), axis=-1)
    return ok


def make_recorder(env: B.Biped, policy_fn: Callable, init_carry: Callable | None, episodes: int, steps: int,
                  batched_params: bool = False) -> Callable[[Any, jax.Array], dict[str, np.ndarray]]:
    """`recorder(params, key)`: `record` as one jitted program, compiled on the first call and
    reused for every params of the same shapes (one per training seed, say).

    Keys: torque [10] (applied, clipped to the limits), torque_demand [10] (the PD torque the
    action asks for at the step's first substep, before clipping), contact_force [2, 3],
    foot_pos [2, 3], v_x, v_forward (the pelvis's forward velocity in its own frame, obs[4], the
    observation's and the demos' definition of speed), height, sole_z [2], x, qpos [17] (for
    envs/biped_render), alive
    (bool: the step happened before any fall), option (int, -1 without options).
    """

    def episode(p, k):
        reset_key, policy_key = jax.random.split(k)
        state = env.reset(reset_key)
        carry = init_carry() if init_carry is not None else ()

        def body(c, step_key):
            state, carry, dead = c
            action, carry2 = policy_fn(p, carry, state.obs, step_key)
            ps = state.pipeline_state
            if env.action_mode == "joint":  # what the PD law asks for before the actuator clips it
                demand = B.pd_demand(B.action_to_target(action), ps.qpos[7:], ps.qvel[6:])
            else:
                demand = jnp.clip(action, -1.0, 1.0) * B.TORQUE_LIMIT
            ns = env.step(state, action)
            fallen = (ns.done > 0) & (ns.info["truncation"] == 0)
            ns = jax.tree.map(lambda new, old: jnp.where(dead, old, new), ns, state)
            option = getattr(carry2, "option", jnp.asarray(-1))
            rec = dict(torque=ns.info["torque"], torque_demand=demand, contact_force=ns.info["contact_force"],
                       foot_pos=ns.info["foot_pos"], v_x=ns.metrics["v_x"], v_forward=ns.obs[4],
                       height=ns.pipeline_state.qpos[2],
                       sole_z=ns.pipeline_state.site_xpos[env.ids.sole_sites][:, 2], x=ns.pipeline_state.qpos[0],
                       qpos=ns.pipeline_state.qpos,
                       alive=~dead, option=jnp.asarray(option, jnp.int32))
            return (ns, carry2, dead | fallen), rec

        _, rec = jax.lax.scan(body, (state, carry, jnp.array(False)), jax.random.split(policy_key, steps))
        return rec

    per_params = jax.vmap(episode, in_axes=(None, 0))
    run = jax.jit(jax.vmap(per_params, in_axes=(0, None)) if batched_params else per_params)

    def recorder(params, key):
        return jax.tree.map(np.asarray, run(params, jax.random.split(key, episodes)))

    return recorder


def record(env: B.Biped, policy_fn: Callable, init_carry: Callable | None, params: Any, key: jax.Array,
           episodes: int, steps: int, batched_params: bool = False) -> dict[str, np.ndarray]:
    """Roll `episodes` episodes of `steps` control steps; numpy arrays with leading [E, steps]
    ([S, E, steps] with `batched_params`: params with a leading seed axis, one program).
    Keys as in `make_recorder`; build a recorder instead to record several params without
    compiling again."""
    return make_recorder(env, policy_fn, init_carry, episodes, steps, batched_params)(params, key)


def summarize(rec: dict[str, np.ndarray], reference_speed) -> dict:
    """Fall-free fraction, forward speed against `reference_speed` (a scalar or one per episode),
    and the fraction of alive steps within Table 1.

    Speed is the mean over the alive steps of the pelvis's forward velocity in its own frame
    (obs[4]), the definition the expert's reference speed uses on its demos, so the ratio
    compares like with like. (World-x displacement over time, `mean_progress_speed`, is also
    reported: it is lower where the robot veers or sways.)"""
    alive = rec["alive"]
    steps = alive.sum(1)
    last = np.maximum(steps - 1, 0)
    distance = rec["x"][np.arange(len(steps)), last] - rec["x"][:, 0]
    progress = distance / np.maximum(steps * DT, 1e-9)
    speeds = np.where(alive, rec["v_forward"], 0.0).sum(1) / np.maximum(steps, 1)
    ok = table1_ok(rec["torque"], rec["contact_force"], rec["foot_pos"])[alive]
    fz = rec["contact_force"][..., 2][alive]
    # The actuator clips torques to Table 1's limits, so the applied ones are within them by
    # construction; what the policy asks for is the honest test of the torque limits.
    demand_ok = np.all(np.abs(rec["torque_demand"]) <= T1["tau"] + 1e-6, axis=-1)[alive] if "torque_demand" in rec else ok[:0]
    return dict(episodes=int(len(steps)), seconds=float(alive.shape[1] * DT),
                fall_free_fraction=float(np.mean(steps == alive.shape[1])),
                mean_steps_alive=float(steps.mean()), mean_speed=float(speeds.mean()),
                mean_progress_speed=float(progress.mean()),
                mean_speed_ratio=float(np.mean(speeds / np.asarray(reference_speed))),
                table1_within_fraction=float(ok.mean()) if ok.size else 0.0,
                torque_demand_within_fraction=float(demand_ok.mean()) if demand_ok.size else float("nan"),
                table1_fz_max=float(fz.max()) if fz.size else 0.0)


def plot(rec: dict[str, np.ndarray], path: str, episode: int = 0, title: str = "", reference_speed=None) -> None:
    """Gait plots of one episode: a filmstrip of the walk (where `rec` has qpos: side-view
    stick figures, envs/biped_render, every 0.5 s of the first 4 s alive), base height,
    forward speed, foot heights, contact forces, torques against their limits and, where the
    policy has options, the option over time."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = int(rec["alive"][episode].sum())
    r = {k: v[episode, :n] for k, v in rec.items()}
    has_options = bool(n) and int(r["option"].max()) >= 0
    t = np.arange(n) * DT
    rows = 6 if has_options else 5
    strip = FILMSTRIP_FRAMES if "qpos" in r and n else 0
    fig = plt.figure(figsize=(11, 2.3 * rows + 0.6 + 1.6 * bool(strip)))
    grid = fig.add_gridspec(rows + bool(strip), max(strip, 1), height_ratios=[0.75] * bool(strip) + [1] * rows)
    if strip:
        from envs import biped_render

        frames = np.linspace(0, min(n - 1, int(4.0 / DT)), strip).round().astype(int)
        biped_render.draw_filmstrip([fig.add_subplot(grid[0, i]) for i in range(strip)], r["qpos"], frames, DT)
    ax = [fig.add_subplot(grid[bool(strip), :])]
    ax += [fig.add_subplot(grid[bool(strip) + i, :], sharex=ax[0]) for i in range(1, rows)]
    ax[0].plot(t, r["height"])
    ax[0].axhline(0.45, color="r", ls="--", lw=0.8, label="fall height")
    ax[0].set_ylabel("base height, m")
    ax[0].legend(fontsize=7)
    ax[1].plot(t, r["v_x"], label="v_x")
    if reference_speed is not None:
        ax[1].axhline(reference_speed, color="k", ls="--", label="expert mean speed")
    ax[1].set_ylabel("forward speed, m/s")
    ax[1].legend(fontsize=7)
    for k, side in enumerate(("left", "right")):
        ax[2].plot(t, r["sole_z"][:, k], label=f"{side} sole z (world)")
        ax[2].plot(t, r["foot_pos"][:, k, 2], ":", label=f"{side} z rel. hip")
    for lim in T1["z"]:
        ax[2].axhline(lim, color="r", ls="--", lw=0.8)
    ax[2].set_ylabel("foot height, m")
    ax[2].legend(fontsize=6, ncol=2)
    for k, side in enumerate(("left", "right")):
        ax[3].plot(t, r["contact_force"][:, k, 2], label=f"{side} f_z")
        ax[3].plot(t, r["contact_force"][:, k, 0], lw=0.7, label=f"{side} f_x")
    ax[3].axhline(T1["fz"][1], color="r", ls="--", lw=0.8)
    ax[3].set_ylabel("contact force, N")
    ax[3].legend(fontsize=6, ncol=2)
    for j in range(10):
        ax[4].plot(t, r["torque"][:, j], lw=0.7, label=B.JOINTS[j])
    for lim in sorted(set(T1["tau"].tolist())):
        ax[4].axhline(lim, color="r", ls="--", lw=0.8)
        ax[4].axhline(-lim, color="r", ls="--", lw=0.8)
    ax[4].set_ylabel("torque, N*m")
    ax[4].legend(fontsize=6, ncol=5)
    if has_options:
        ax[5].step(t, r["option"], where="post")
        ax[5].set_ylabel("option")
        ax[5].yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))  # options are integers
    ax[-1].set_xlabel("time, s")
    fig.suptitle(title or "biped gait")
    # Leave the top for the title: the filmstrip's frame labels sit right under it.
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=80)
    plt.close(fig)
