"""Synthetic non-Markov demonstrations with a known hidden mode.

``switching_linear``: a point s in R^d driven by an expert that switches among M
feedback laws on a hidden semi-Markov schedule (docs/design.md section 4's recipe, on a
system small enough to test in seconds):

    mode m has a goal g_m; goals lie evenly on a circle (d = 2) or spread on a sphere
    (d >= 3) of radius ``goal_radius`` (on a line segment for d = 1)
    a_t     = gain * (g_{m_t} - s_t) + N(0, action_noise^2 I)
    s_{t+1} = s_t + dt * a_t + N(0, dynamics_noise^2 I),   s_0 ~ N(0, start_scale^2 I)
    r_t     = -||g_{m_t} - s_t||^2 - 0.1 ||a_t||^2        (tracking cost of the active goal)
    durations ~ Uniform{min_duration..max_duration}; the next mode is uniform over the
    other modes (the first is uniform over all)

The observation is s_t alone, so the data are not Markov in the observation: at the
same s, different modes' actions differ by gain * (g_m - g_m'), which with the defaults
(|g_m - g_m'| >= 2.1, gain 1.5) is about 30 times the action noise, so the mode is
recoverable from (s, a) by an option model with K = M options.

``markov_control``: the same system with one mode, the Markov control dataset.

Trajectories shorter than the horizon (``min_length``) are padded with zeros in every
field, mask False. Arrays are float32 (obs, act, reward), int32 (mode), bool (mask).

CLI: ``python -m spffo_jax.data.synthetic --out data/synthetic/switching.npz``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from spffo_jax.data.demonstrations import Demonstrations

# Weight of the action cost in the reward: small, so the reward mostly measures tracking.
_ACTION_COST = 0.1


def goals(num_modes: int, obs_dim: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """float [num_modes, obs_dim]: well-separated goal points at distance ``radius``.

    Deterministic for d <= 2 or num_modes <= 2d (circle / cross-polytope vertices);
    otherwise farthest-point selection among random unit vectors drawn from ``rng``.
    """
    if num_modes == 1:
        g = np.zeros((1, obs_dim))
        g[0, 0] = radius  # away from the start, so the single mode still has to move
        return g
    if obs_dim == 1:
        return np.linspace(-radius, radius, num_modes)[:, None]
    if obs_dim == 2:
        angle = 2 * np.pi * np.arange(num_modes) / num_modes
        return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    if num_modes <= 2 * obs_dim:
        # +e0, -e0, +e1, -e1, ...: every pair at least radius * sqrt(2) apart.
        g = np.zeros((num_modes, obs_dim))
        m = np.arange(num_modes)
        g[m, m // 2] = np.where(m % 2 == 0, radius, -radius)
        return g
    cand = rng.normal(size=(4096, obs_dim))
    cand /= np.linalg.norm(cand, axis=1, keepdims=True)
    chosen = [0]
    dist = np.linalg.norm(cand - cand[0], axis=1)
    for _ in range(num_modes - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(cand - cand[chosen[-1]], axis=1))
    return radius * cand[chosen]


def mode_schedule(
    horizon: int, num_modes: int, min_duration: int, max_duration: int, rng: np.random.Generator
) -> np.ndarray:
    """int [horizon]: a semi-Markov mode sequence (durations uniform, next mode != current)."""
    mode = np.empty(horizon, dtype=np.int32)
    t, m = 0, int(rng.integers(num_modes))
    while t < horizon:
        dur = int(rng.integers(min_duration, max_duration + 1))
        mode[t : t + dur] = m
        t += dur
        if num_modes > 1:
            # Uniform over the other modes: shift by 1..M-1 modulo M.
            m = (m + int(rng.integers(1, num_modes))) % num_modes
    return mode


def switching_linear(
    num_trajectories: int = 256,
    horizon: int = 200,
    num_modes: int = 4,
    obs_dim: int = 2,
    seed: int = 0,
    *,
    min_duration: int = 10,
    max_duration: int = 30,
    gain: float = 1.5,
    action_noise: float = 0.1,
    dynamics_noise: float = 0.01,
    dt: float = 0.1,
    goal_radius: float = 1.5,
    start_scale: float = 0.1,
    min_length: int | None = None,
) -> Demonstrations:
    """Demonstrations of the switching linear system (module docstring has the equations).

    Returns obs [N, T, obs_dim], act [N, T, obs_dim], mask [N, T], mode [N, T],
    reward [N, T]. With ``min_length`` set, each trajectory's length is uniform in
    [min_length, horizon]; otherwise every trajectory has length ``horizon``.
    Reproducible: everything is drawn from ``np.random.default_rng(seed)``.
    """
    if num_trajectories < 1 or horizon < 1 or num_modes < 1 or obs_dim < 1:
        raise ValueError("num_trajectories, horizon, num_modes and obs_dim must be >= 1")
    if not 1 <= min_duration <= max_duration:
        raise ValueError(f"need 1 <= min_duration <= max_duration, got {min_duration}, {max_duration}")
    if min_length is not None and not 1 <= min_length <= horizon:
        raise ValueError(f"need 1 <= min_length <= horizon, got {min_length}")
    params = dict(
        num_trajectories=num_trajectories, horizon=horizon, num_modes=num_modes, obs_dim=obs_dim,
        min_duration=min_duration, max_duration=max_duration, gain=gain, action_noise=action_noise,
        dynamics_noise=dynamics_noise, dt=dt, goal_radius=goal_radius, start_scale=start_scale,
        min_length=min_length,
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    n, d = num_trajectories, obs_dim
    g = goals(num_modes, d, goal_radius, rng)
    mode = np.stack([mode_schedule(horizon, num_modes, min_duration, max_duration, rng) for _ in range(n)])

    obs = np.empty((n, horizon, d))
    act = np.empty((n, horizon, d))
    s = start_scale * rng.normal(size=(n, d))
    for t in range(horizon):  # vectorised over trajectories; T is small
        a = gain * (g[mode[:, t]] - s) + action_noise * rng.normal(size=(n, d))
        obs[:, t], act[:, t] = s, a
        s = s + dt * a + dynamics_noise * rng.normal(size=(n, d))
    reward = -((g[mode] - obs) ** 2).sum(-1) - _ACTION_COST * (act**2).sum(-1)

    if min_length is None:
        lengths = np.full(n, horizon)
    else:
        lengths = rng.integers(min_length, horizon + 1, size=n)
    mask = np.arange(horizon)[None, :] < lengths[:, None]
    obs, act = obs * mask[..., None], act * mask[..., None]
    reward, mode = reward * mask, mode * mask

    returns = reward.sum(axis=1)
    meta = {
        "task": "switching_linear" if num_modes > 1 else "markov_control",
        "generator": "spffo_jax.data.synthetic.switching_linear",
        "seed": int(seed),
        "params": params,
        "markov": num_modes == 1,
        "goals": g.tolist(),
        "observation": "s_t (the mode is hidden)",
        "reward": f"r_t = -||g_(m_t) - s_t||^2 - {_ACTION_COST} ||a_t||^2",
        "expert_return_mean": float(returns.mean()),
        "expert_return_std": float(returns.std()),
    }
    return Demonstrations.create(
        obs=obs.astype(np.float32),
        act=act.astype(np.float32),
        mask=mask,
        mode=mode.astype(np.int32),
        reward=reward.astype(np.float32),
        meta=meta,
    )


def _finish(obs, act, mode, reward, lengths, meta) -> Demonstrations:
    """Mask by `lengths`, zero the padding, and pack a Demonstrations."""
    horizon = obs.shape[1]
    mask = np.arange(horizon)[None, :] < lengths[:, None]
    obs, act = obs * mask[..., None], act * mask[..., None]
    reward, mode = reward * mask, mode * mask
    returns = reward.sum(axis=1)
    meta = {**meta, "expert_return_mean": float(returns.mean()), "expert_return_std": float(returns.std())}
    return Demonstrations.create(obs=obs.astype(np.float32), act=act.astype(np.float32), mask=mask,
                                 mode=mode.astype(np.int32), reward=reward.astype(np.float32), meta=meta)


def _lengths(rng, n, horizon, min_length):
    if min_length is None:
        return np.full(n, horizon)
    if not 1 <= min_length <= horizon:
        raise ValueError(f"need 1 <= min_length <= horizon, got {min_length}")
    return rng.integers(min_length, horizon + 1, size=n)


def point_mass(num_trajectories: int = 64, horizon: int = 200, num_modes: int = 3, seed: int = 0, *,
               min_duration: int = 20, max_duration: int = 60, kp: float = 2.0, kd: float = 2.0,
               action_noise: float = 0.1, dt: float = 0.1, goal_radius: float = 1.5, start_scale: float = 0.1,
               min_length: int | None = None) -> Demonstrations:
    """A 2-D point mass (position p and velocity v observed) whose expert steers, by acceleration,
    towards one of M goals that switch on a hidden semi-Markov schedule:

        a_t = kp (g_{m_t} - p_t) - kd v_t + N(0, action_noise^2 I),   v_{t+1} = v_t + dt a_t,
        p_{t+1} = p_t + dt v_{t+1}.

    Unlike `switching_linear` the velocity is in the state, so the state partly gives the active
    goal away (the mass moves towards it), as on the locomotion tasks; the action still
    depends on the hidden goal at any state."""
    if num_trajectories < 1 or horizon < 1 or num_modes < 1 or not 1 <= min_duration <= max_duration:
        raise ValueError("need num_trajectories, horizon, num_modes >= 1 and 1 <= min_duration <= max_duration")
    params = dict(num_trajectories=num_trajectories, horizon=horizon, num_modes=num_modes, min_duration=min_duration,
                  max_duration=max_duration, kp=kp, kd=kd, action_noise=action_noise, dt=dt, goal_radius=goal_radius,
                  start_scale=start_scale, min_length=min_length)
    rng = np.random.default_rng(seed)
    n = num_trajectories
    g = goals(num_modes, 2, goal_radius, rng)
    mode = np.stack([mode_schedule(horizon, num_modes, min_duration, max_duration, rng) for _ in range(n)])
    obs, act = np.empty((n, horizon, 4)), np.empty((n, horizon, 2))
    p, v = start_scale * rng.normal(size=(n, 2)), np.zeros((n, 2))
    for t in range(horizon):
        a = kp * (g[mode[:, t]] - p) - kd * v + action_noise * rng.normal(size=(n, 2))
        obs[:, t], act[:, t] = np.concatenate([p, v], axis=1), a
        v = v + dt * a
        p = p + dt * v
    reward = -((g[mode] - obs[..., :2]) ** 2).sum(-1) - _ACTION_COST * (act**2).sum(-1)
    meta = {"task": "point_mass", "generator": "spffo_jax.data.synthetic.point_mass", "seed": int(seed), "params": params,
            "goals": g.tolist(), "observation": "(p_t, v_t) (the goal is hidden)"}
    return _finish(obs, act, mode, reward, _lengths(rng, n, horizon, min_length), meta)


def hidden_stage(num_trajectories: int = 64, horizon: int = 200, num_modes: int = 3, seed: int = 0, *,
                 min_duration: int = 20, max_duration: int = 60, stage_gap: float = 1.0, stage_noise: float = 0.5,
                 kp: float = 2.0, kd: float = 2.0, action_noise: float = 0.1, dt: float = 0.1,
                 wander_every: int = 40, wander_radius: float = 1.0, min_length: int | None = None) -> Demonstrations:
    """A stage that no Markov policy can infer from the state, velocities included.

    A 2-D point mass is steered by acceleration u_t towards a wander point w_t that is redrawn
    every `wander_every` steps independently of the stage, so the state's distribution is the
    same in every stage. The observation is (p_t, v_t, w_t): the wander point is shown (a
    visible waypoint), because a hidden one would be a second persistent hidden variable,
    and a far louder one than the stage: with it hidden, EM spent the options on explaining
    u by w (per-option u std 0.4-0.75 against the 0.1 of the noise, the stage recovered at
    0.41 with K = 3). The action has a third component, a command
    z_t ~ N(stage_gap * m_t, stage_noise^2) that depends on the hidden stage m_t only (think
    of a gripper or a tool setting) and does not move the mass:

        a_t = (kp (w_t - p_t) - kd v_t + N(0, action_noise^2 I),  z_t).

    With stage_noise = stage_gap / 2 one step's z says little about the stage (neighbouring
    stages overlap), so recovering it needs the stage's persistence over time."""
    if num_trajectories < 1 or horizon < 1 or num_modes < 1 or not 1 <= min_duration <= max_duration:
        raise ValueError("need num_trajectories, horizon, num_modes >= 1 and 1 <= min_duration <= max_duration")
    params = dict(num_trajectories=num_trajectories, horizon=horizon, num_modes=num_modes, min_duration=min_duration,
                  max_duration=max_duration, stage_gap=stage_gap, stage_noise=stage_noise, kp=kp, kd=kd,
                  action_noise=action_noise, dt=dt, wander_every=wander_every, wander_radius=wander_radius,
                  min_length=min_length)
    rng = np.random.default_rng(seed)
    n = num_trajectories
    mode = np.stack([mode_schedule(horizon, num_modes, min_duration, max_duration, rng) for _ in range(n)])
    obs, act, reward = np.empty((n, horizon, 6)), np.empty((n, horizon, 3)), np.empty((n, horizon))
    p, v = np.zeros((n, 2)), np.zeros((n, 2))
    w = wander_radius * rng.uniform(-1, 1, size=(n, 2))
    for t in range(horizon):
        if t and t % wander_every == 0:
            w = wander_radius * rng.uniform(-1, 1, size=(n, 2))
        u = kp * (w - p) - kd * v + action_noise * rng.normal(size=(n, 2))
        z = stage_gap * mode[:, t] + stage_noise * rng.normal(size=n)
        obs[:, t], act[:, t] = np.concatenate([p, v, w], axis=1), np.concatenate([u, z[:, None]], axis=1)
        reward[:, t] = -((w - p) ** 2).sum(-1) - _ACTION_COST * (u**2).sum(-1)  # tracking the wander point
        v = v + dt * u
        p = p + dt * v
    meta = {"task": "hidden_stage", "generator": "spffo_jax.data.synthetic.hidden_stage", "seed": int(seed),
            "params": params, "observation": "(p_t, v_t, w_t) (the stage is hidden and independent of the state)"}
    return _finish(obs, act, mode, reward, _lengths(rng, n, horizon, min_length), meta)


GENERATORS = {"switching_linear": switching_linear, "point_mass": point_mass, "hidden_stage": hidden_stage}


def oracle_log_emit(ds: Demonstrations) -> np.ndarray:
    """log p(a_t | s_t, m_t = k) [N, T, M] under the generator's own action model: what a model
    given the true mode can know, for deciding whether an instance is identifiable at all."""
    meta = ds.meta
    name = str(meta.get("generator", "")).rsplit(".", 1)[-1]
    if name not in GENERATORS or "params" not in meta:
        raise ValueError(f"no oracle for generator {meta.get('generator')!r}: the dataset must come from "
                         f"spffo_jax.data.synthetic ({', '.join(GENERATORS)}) with its params in meta")
    prm = meta["params"]
    obs, act = np.asarray(ds.obs, float), np.asarray(ds.act, float)
    m = prm["num_modes"]

    def gauss(x, mean, std):
        return np.sum(-0.5 * ((x - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=-1)

    if name == "switching_linear":
        g = np.asarray(meta["goals"])
        means = prm["gain"] * (g[None, None] - obs[:, :, None, :])
        return gauss(act[:, :, None, :], means, prm["action_noise"])
    if name == "point_mass":
        g = np.asarray(meta["goals"])
        p, v = obs[..., None, :2], obs[..., None, 2:]
        means = prm["kp"] * (g[None, None] - p) - prm["kd"] * v
        return gauss(act[:, :, None, :], means, prm["action_noise"])
    if name == "hidden_stage":
        z = act[..., 2:3]
        centres = prm["stage_gap"] * np.arange(m)[None, None, :, None]
        return gauss(z[:, :, None, :], centres, prm["stage_noise"])  # u does not depend on the stage
    raise ValueError(f"no oracle for generator {meta['generator']!r}")


def markov_control(num_trajectories: int = 256, horizon: int = 200, obs_dim: int = 2, seed: int = 0, **kwargs):
    """The Markov control: ``switching_linear`` with a single mode, so a_t depends on s_t only."""
    return switching_linear(num_trajectories, horizon, num_modes=1, obs_dim=obs_dim, seed=seed, **kwargs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m spffo_jax.data.synthetic",
        description="Write a synthetic switching-linear demonstration dataset (.npz) with a hidden mode.",
    )
    parser.add_argument("--out", required=True, help="output .npz path (parent dirs are created)")
    parser.add_argument("--num-trajectories", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--num-modes", type=int, default=4)
    parser.add_argument("--obs-dim", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-duration", type=int, default=10)
    parser.add_argument("--max-duration", type=int, default=30)
    parser.add_argument("--action-noise", type=float, default=0.1)
    parser.add_argument("--min-length", type=int, default=None, help="if set, lengths ~ U[min_length, horizon]")
    parser.add_argument("--markov", action="store_true", help="write the single-mode Markov control instead")
    args = parser.parse_args(argv)
    try:
        demos = switching_linear(
            num_trajectories=args.num_trajectories,
            horizon=args.horizon,
            num_modes=1 if args.markov else args.num_modes,
            obs_dim=args.obs_dim,
            seed=args.seed,
            min_duration=args.min_duration,
            max_duration=args.max_duration,
            action_noise=args.action_noise,
            min_length=args.min_length,
        )
    except ValueError as e:
        parser.error(str(e))  # exits with code 2 and the usage line
    demos.save(args.out)
    print(f"wrote {args.out}: {demos!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
