"""Fidelity of the closed-loop behaviour to the demonstrations: what the return cannot see.

The return of a speed-command task does not depend on following the hidden command, so a
flat policy that averages the modes can score as well as one that reproduces them. These
numbers compare the *distribution* of behaviour, measured the same way on the demos and on
the learned policy's evaluation rollouts (from the observations alone, so both sides use
one definition):

* speed-command tasks: the 1-D Wasserstein distance between the forward-speed distributions;
  the fraction of time spent near each commanded speed (within half the smallest gap between
  two commanded speeds, one window for all); and the dwell times between switches of the nearest commanded speed (runs of
  at least `MIN_RUN` steps, so noise does not count as a switch), with the Wasserstein
  distance between the two dwell distributions;
* staged tasks (pusher, humanoidstandup): the rest/work alternation, a step being rest when
  the action's RMS is below `REST_RMS` (the demos rest with exactly zero action): the
  fraction of time at rest and the rest and work dwell distributions;
* the biped: the gait's phase durations, the times between successive zero crossings of the
  left hip pitch about its mean (a half gait cycle), against the expert's.

`report(task, ds, rollout)` returns a dict for summary.json; lower distances are closer to
the demonstrations. Tasks without a hidden mechanism get None.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import wasserstein_distance

#: Observation index of the root's forward (x) velocity, qvel[0], per task (checked against
#: the envs in tests/test_fidelity.py). The biped's obs[4] is the pelvis-frame forward velocity.
FORWARD_VELOCITY_INDEX = {"ant": 13, "halfcheetah": 8, "hopper": 5, "walker2d": 8, "humanoid": 22, "swimmer": 3,
                          "biped": 4}
BIPED_LEFT_HIP_PITCH = 12  # obs[10:20] are the joint angles: hip yaw, roll, pitch, knee, ankle per leg
MIN_RUN = 10  # steps: a shorter run of one commanded speed is noise, not a switch
REST_RMS = 0.05  # RMS of the action below which a step counts as rest


def wasserstein(a, b) -> float | None:
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    return float(wasserstein_distance(a, b)) if a.size and b.size else None


def runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """(label, length) of the maximal runs of equal labels of one trajectory."""
    out, start = [], 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            out.append((int(labels[start]), t - start))
            start = t
    return out


def dwell_times(labels: np.ndarray, min_run: int = MIN_RUN) -> list[int]:
    """Steps between switches of one trajectory's labels, after merging runs shorter than
    `min_run` into the run before them (a short first run, which has none before it, into the
    run after it); the first and last runs are cut by the episode, so only the runs between
    two switches count."""
    merged: list[list[int]] = []
    for label, length in runs(labels):
        if merged and (length < min_run or merged[-1][0] == label):
            merged[-1][1] += length
        else:
            merged.append([label, length])
    # E.g. the first steps from rest, labelled the slowest speed while the robot accelerates:
    # without this the segment they lead into, cut by the episode start, would count as a dwell.
    if len(merged) > 1 and merged[0][1] < min_run:
        merged[1][1] += merged.pop(0)[1]
    return [length for _, length in merged[1:-1]]


def _per_trajectory(x: np.ndarray, mask: np.ndarray):
    for row, m in zip(x, mask):
        yield row[: int(m.sum())]


def speed_command(speeds, v_demo, m_demo, v_pol, m_pol) -> dict:
    speeds = np.asarray(speeds, float)
    gap = np.min(np.diff(np.sort(speeds))) / 2.0

    def near(v):
        return {f"{c:g}": float(np.mean(np.abs(v - c) < gap)) for c in speeds}

    def nearest(v):
        return np.argmin(np.abs(v[..., None] - speeds), axis=-1)

    demo_v, pol_v = v_demo[m_demo], v_pol[m_pol]
    occupancy = {"demos": near(demo_v), "policy": near(pol_v)}
    d_dwell = [d for tr in _per_trajectory(nearest(v_demo), m_demo) for d in dwell_times(tr)]
    p_dwell = [d for tr in _per_trajectory(nearest(v_pol), m_pol) for d in dwell_times(tr)]
    return {"speed_wasserstein": wasserstein(pol_v, demo_v),
            "speed_mean": {"demos": float(demo_v.mean()), "policy": float(pol_v.mean())},
            "time_near_command": occupancy,
            "time_near_command_l1": float(sum(abs(occupancy["demos"][k] - occupancy["policy"][k]) for k in occupancy["demos"])),
            "dwell_steps": {"demos": _stats(d_dwell), "policy": _stats(p_dwell)},
            "dwell_wasserstein": wasserstein(p_dwell, d_dwell)}


def rest_work(a_demo, m_demo, a_pol, m_pol) -> dict:
    def rest(a):
        return np.sqrt(np.mean(np.asarray(a, float) ** 2, axis=-1)) < REST_RMS

    out = {}
    for name, (a, m) in {"demos": (a_demo, m_demo), "policy": (a_pol, m_pol)}.items():
        r = rest(a)
        dw = {0: [], 1: []}
        for tr in _per_trajectory(r.astype(int), m):
            for label, length in runs(tr)[1:-1]:
                dw[label].append(length)
        out[name] = {"rest_fraction": float(r[m].mean()), "rest_dwell": _stats(dw[1]), "work_dwell": _stats(dw[0]),
                     "_dwell": dw}
    report = {"rest_fraction": {k: out[k]["rest_fraction"] for k in out},
              "rest_dwell_steps": {k: out[k]["rest_dwell"] for k in out},
              "work_dwell_steps": {k: out[k]["work_dwell"] for k in out},
              "rest_dwell_wasserstein": wasserstein(out["policy"]["_dwell"][1], out["demos"]["_dwell"][1]),
              "work_dwell_wasserstein": wasserstein(out["policy"]["_dwell"][0], out["demos"]["_dwell"][0])}
    return report


def phase_durations(angle: np.ndarray, mask: np.ndarray, centre: float) -> list[int]:
    """Steps between successive crossings of `centre` by each trajectory's angle (half cycles)."""
    out = []
    for tr in _per_trajectory(angle - centre, mask):
        sign = np.signbit(tr)
        cross = np.flatnonzero(sign[1:] != sign[:-1])
        out += np.diff(cross).tolist()
    return [int(d) for d in out if d >= 2]  # a chatter across the centre is not a phase


def gait(obs_demo, m_demo, obs_pol, m_pol) -> dict:
    centre = float(obs_demo[..., BIPED_LEFT_HIP_PITCH][m_demo].mean())  # the expert's, for both
    d = phase_durations(obs_demo[..., BIPED_LEFT_HIP_PITCH], m_demo, centre)
    p = phase_durations(obs_pol[..., BIPED_LEFT_HIP_PITCH], m_pol, centre)
    return {"phase_steps": {"demos": _stats(d), "policy": _stats(p)}, "phase_wasserstein": wasserstein(p, d)}


def _stats(x) -> dict:
    x = np.asarray(x, float)
    if not x.size:
        return {"count": 0, "mean": None, "median": None}
    return {"count": int(x.size), "mean": float(x.mean()), "median": float(np.median(x))}


def report(task: str, ds, rollout) -> dict | None:
    """Fidelity of evaluation rollouts (envs.Rollout with obs, act, mask of [S, E, T, ...]) to `ds`,
    per seed and averaged over seeds: {"per_seed": [...], "mean": {distance: mean over seeds}}."""
    from envs import commands

    if rollout is None or getattr(rollout, "obs", None) is None:
        return None
    obs, act, mask = (np.asarray(x) for x in (rollout.obs, rollout.act, rollout.mask))
    d_obs, d_act, d_mask = np.asarray(ds.obs, float), np.asarray(ds.act, float), np.asarray(ds.mask)
    per_seed = []
    for s in range(obs.shape[0]):
        if task in commands.SPEEDS and task in FORWARD_VELOCITY_INDEX:
            i = FORWARD_VELOCITY_INDEX[task]
            per_seed.append(speed_command(commands.SPEEDS[task], d_obs[..., i], d_mask, obs[s][..., i], mask[s]))
        elif task in commands.STAGED:
            per_seed.append(rest_work(d_act, d_mask, act[s], mask[s]))
        elif task == "biped":
            per_seed.append(gait(d_obs, d_mask, obs[s], mask[s]))
        else:
            return None
    # A distance is averaged over the seeds that have it (a seed whose policy never switches has
    # no dwell times), whichever seed comes first.
    distances = [k for k in per_seed[0]
                 if k.endswith(("wasserstein", "_l1")) and any(p[k] is not None for p in per_seed)]
    values = {k: [p[k] for p in per_seed if p[k] is not None] for k in distances}
    # "seeds": how many seeds each mean is over, so a table can say when it is fewer than all.
    return {"per_seed": per_seed, "mean": {k: float(np.mean(v)) for k, v in values.items()},
            "std": {k: float(np.std(v)) for k, v in values.items()},
            "seeds": {k: len(v) for k, v in values.items()}, "primary": primary(task)}


def primary(task: str) -> str | None:
    """The distance the fidelity table shows for `task` (lower is closer to the demos)."""
    from envs import commands

    if task in commands.SPEEDS:
        return "speed_wasserstein"
    if task in commands.STAGED:
        return "rest_dwell_wasserstein"
    return "phase_wasserstein" if task == "biped" else None
