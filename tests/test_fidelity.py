"""Specifications of spffo_jax/evaluation/fidelity.py: the closed-loop fidelity metrics.

Everything here runs on hand-made numpy data with known answers (no MJX stepping, no
compiled env programs), except the observation-layout checks of FORWARD_VELOCITY_INDEX and
the biped's indices, which build the envs (cheap: a model load each) and call only their
observation functions on hand-made states.
"""

from __future__ import annotations

import types

import mujoco
import numpy as np
import pytest

from spffo_jax.data import Demonstrations
from spffo_jax.evaluation import fidelity

CHEETAH_SPEEDS = (1.5, 3.0, 5.0)
CHEETAH_OBS_DIM = 17


# ------------------------------------------------------------------------ helpers
def _rollout(obs, act, mask):
    """What report() gets: envs.Rollout with obs/act/mask of [S, E, T, ...]."""
    from envs import Rollout

    obs, act, mask = np.asarray(obs, np.float32), np.asarray(act, np.float32), np.asarray(mask, bool)
    s, e = mask.shape[:2]
    return Rollout(returns=np.zeros((s, e)), lengths=mask.sum(-1), obs=obs, act=act, mask=mask)


def _segments(segs, noise=0.0, rng=None):
    """Concatenated constant pieces [(value, length), ...], plus Gaussian noise."""
    v = np.concatenate([np.full(n, float(c)) for c, n in segs])
    return v if not noise else v + noise * rng.standard_normal(v.size)


def _switching_speeds(rng, n, horizon, speeds=CHEETAH_SPEEDS, lo=100, hi=300, noise=0.15):
    """[n, horizon] speeds of a demonstrator following a semi-Markov command (the Schedule's
    rule: segments of U{lo..hi} steps, then a jump to a different speed)."""
    out = np.empty((n, horizon))
    for i in range(n):
        segs, total, k = [], 0, int(rng.integers(len(speeds)))
        while total < horizon:
            length = int(rng.integers(lo, hi + 1))
            segs.append((speeds[k], length))
            total += length
            k = (k + int(rng.integers(1, len(speeds)))) % len(speeds)
        out[i] = _segments(segs, noise, rng)[:horizon]
    return out


def _obs_with(column, index, obs_dim, rng):
    """[..., obs_dim] observations: `column` at `index`, unrelated noise of a very different
    scale elsewhere (so a metric that read another column would get other numbers)."""
    obs = 10.0 + 7.0 * rng.standard_normal(column.shape + (obs_dim,))
    obs[..., index] = column
    return obs


# -------------------------------------------------------------------- wasserstein
def test_wasserstein_of_a_shift_is_the_shift_and_none_without_data():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(500)
    assert fidelity.wasserstein(x + 0.7, x) == pytest.approx(0.7)
    assert fidelity.wasserstein(x, x - 2.5) == pytest.approx(2.5)
    assert fidelity.wasserstein(x, x) == pytest.approx(0.0, abs=1e-12)
    # Point masses: half the mass moves by 1.
    assert fidelity.wasserstein([0.0, 1.0], [0.0, 0.0]) == pytest.approx(0.5)
    assert fidelity.wasserstein([[1.0], [3.0]], [2.0]) == pytest.approx(1.0)  # any shape, flattened
    assert fidelity.wasserstein([], x) is None
    assert fidelity.wasserstein(x, []) is None
    assert fidelity.wasserstein([], []) is None


# -------------------------------------------------------------- runs / dwell times
def test_runs_are_the_maximal_runs_of_equal_labels():
    assert fidelity.runs(np.array([0, 0, 1, 1, 1, 0])) == [(0, 2), (1, 3), (0, 1)]
    assert fidelity.runs(np.array([2])) == [(2, 1)]
    assert fidelity.runs(np.array([], int)) == []
    assert fidelity.runs(np.array([1, 1, 1, 1])) == [(1, 4)]
    labels = np.repeat([0, 2, 1, 2], [3, 5, 1, 4])
    assert fidelity.runs(labels) == [(0, 3), (2, 5), (1, 1), (2, 4)]
    assert sum(n for _, n in fidelity.runs(labels)) == labels.size


def test_dwell_times_count_only_runs_between_two_switches():
    labels = np.repeat([0, 1, 2, 0], [30, 20, 25, 40])
    assert fidelity.dwell_times(labels) == [20, 25]  # the first (30) and last (40) are cut by the episode
    assert fidelity.dwell_times(np.repeat([0, 1], [30, 40])) == []  # one switch: no complete run
    assert fidelity.dwell_times(np.zeros(100, int)) == []
    assert fidelity.dwell_times(np.array([], int)) == []


def test_dwell_times_merge_short_runs_into_the_run_before_them():
    # A 3-step blip of label 2 inside a run of 1 is noise: 1 is one run of 20 + 3 + 20 steps.
    labels = np.repeat([0, 1, 2, 1, 0], [30, 20, 3, 20, 30])
    assert fidelity.dwell_times(labels) == [43]
    # A short run between two different labels joins the one before: the switch 1 -> 2 stays.
    labels = np.repeat([0, 1, 0, 2, 1], [30, 20, 4, 25, 30])
    assert fidelity.dwell_times(labels) == [24, 25]
    # The threshold: runs of exactly min_run steps count, one step fewer does not.
    labels = np.repeat([0, 1, 0, 1], [30, fidelity.MIN_RUN, 30, 30])
    assert fidelity.dwell_times(labels) == [fidelity.MIN_RUN, 30]
    labels = np.repeat([0, 1, 0, 1], [30, fidelity.MIN_RUN - 1, 30, 30])
    assert fidelity.dwell_times(labels) == []  # 0 (30 + 9 + 30) then 1: one switch
    assert fidelity.dwell_times(labels, min_run=5) == [9, 30]
    # A short last run merges into the one before it, which is then the (cut) last run.
    labels = np.repeat([0, 1, 2, 0], [30, 20, 25, 4])
    assert fidelity.dwell_times(labels) == [20]


def test_a_short_first_run_does_not_make_the_cut_first_segment_a_dwell():
    """An episode starting from rest labels its first steps with the slowest speed while the
    robot accelerates: that blip is noise, and the segment it belongs to is still the first
    one, cut by the episode start, so it must not count as a dwell between two switches."""
    labels = np.repeat([0, 1, 2, 1], [4, 150, 120, 100])
    assert fidelity.dwell_times(labels) == [120]
    labels = np.repeat([2, 0, 1, 0, 1], [3, 40, 60, 70, 50])
    assert fidelity.dwell_times(labels) == [60, 70]
    # Speeds: a cheetah accelerating from 0 to its 3 m/s command for 5 steps, then switching.
    v = np.concatenate([np.linspace(0.0, 2.2, 5), np.full(150, 3.0), np.full(120, 5.0), np.full(100, 3.0)])
    d = fidelity.speed_command(CHEETAH_SPEEDS, v[None], np.ones((1, v.size), bool), v[None], np.ones((1, v.size), bool))
    assert d["dwell_steps"]["demos"] == {"count": 1, "mean": 120.0, "median": 120.0}


# ------------------------------------------------------------------ speed metrics
def test_speed_command_known_answers():
    demo_v = _segments([(1.5, 50), (3.0, 120), (5.0, 80), (1.5, 60)])  # 310 steps
    pol_v = _segments([(3.0, 100), (5.0, 150), (1.5, 100)])  # 350 steps
    d = fidelity.speed_command(CHEETAH_SPEEDS, demo_v[None], np.ones((1, 310), bool),
                               pol_v[None], np.ones((1, 350), bool))
    assert d["dwell_steps"]["demos"] == {"count": 2, "mean": 100.0, "median": 100.0}
    assert d["dwell_steps"]["policy"] == {"count": 1, "mean": 150.0, "median": 150.0}
    assert d["dwell_wasserstein"] == pytest.approx(50.0)  # 150 against {120, 80}
    assert d["time_near_command"]["demos"] == pytest.approx({"1.5": 110 / 310, "3": 120 / 310, "5": 80 / 310})
    assert d["time_near_command"]["policy"] == pytest.approx({"1.5": 100 / 350, "3": 100 / 350, "5": 150 / 350})
    assert d["time_near_command_l1"] == pytest.approx(
        abs(110 / 310 - 100 / 350) + abs(120 / 310 - 100 / 350) + abs(80 / 310 - 150 / 350))
    # W1 of two distributions on {1.5, 3, 5}: the integral of |F_demo - F_policy|.
    f_d, f_p = np.cumsum([110, 120]) / 310, np.cumsum([100, 100]) / 350
    assert d["speed_wasserstein"] == pytest.approx(float(np.abs(f_d - f_p) @ [1.5, 2.0]))
    assert d["speed_mean"]["demos"] == pytest.approx(demo_v.mean())
    assert d["speed_mean"]["policy"] == pytest.approx(pol_v.mean())


def test_time_near_command_uses_half_the_gap_between_speeds():
    speeds = (0.5, 1.0, 1.5)  # evenly spaced: a window of 0.25 either side of each
    v = np.array([[0.5, 0.74, 1.2, 1.3, 2.0, 0.0, 1.76, 1.0]])
    d = fidelity.speed_command(speeds, v, np.ones(v.shape, bool), v, np.ones(v.shape, bool))
    assert d["time_near_command"]["demos"] == pytest.approx({"0.5": 2 / 8, "1": 2 / 8, "1.5": 1 / 8})
    assert d["time_near_command_l1"] == 0.0 and d["speed_wasserstein"] == pytest.approx(0.0, abs=1e-12)


def test_speed_command_ignores_padded_steps():
    rng = np.random.default_rng(1)
    demo = _switching_speeds(rng, 3, 700)
    pol = _switching_speeds(rng, 2, 700)
    d_mask, p_mask = np.ones(demo.shape, bool), np.ones(pol.shape, bool)
    d_mask[1, 400:], p_mask[0, 250:] = False, False  # episodes that ended early
    d_pad, p_pad = demo.copy(), pol.copy()
    d_pad[~d_mask], p_pad[~p_mask] = 99.0, -40.0  # garbage after the end
    a = fidelity.speed_command(CHEETAH_SPEEDS, demo, d_mask, pol, p_mask)
    b = fidelity.speed_command(CHEETAH_SPEEDS, d_pad, d_mask, p_pad, p_mask)
    assert a == b
    assert b["speed_mean"]["demos"] == pytest.approx(demo[d_mask].mean())
    # The padded tail is not a run: the valid part of trajectory 1 ends its last (cut) run.
    only = fidelity.speed_command(CHEETAH_SPEEDS, demo[1:2, :400], np.ones((1, 400), bool),
                                  demo[1:2, :400], np.ones((1, 400), bool))
    solo = fidelity.speed_command(CHEETAH_SPEEDS, d_pad[1:2], d_mask[1:2], d_pad[1:2], d_mask[1:2])
    assert solo["dwell_steps"] == only["dwell_steps"]


@pytest.fixture(scope="module")
def cheetah():
    """Demos of a cheetah following a hidden switching speed command; three 'policies':
    one reproducing the switching, one averaging the modes (a constant speed at the demos'
    mean) and one switching the right speeds far too often."""
    rng = np.random.default_rng(2)
    n, horizon = 8, 1000
    i = fidelity.FORWARD_VELOCITY_INDEX["halfcheetah"]
    demo_v = _switching_speeds(rng, n, horizon)
    ds = Demonstrations.create(obs=_obs_with(demo_v, i, CHEETAH_OBS_DIM, rng),
                               act=rng.uniform(-1, 1, (n, horizon, 6)), meta={"task": "halfcheetah"})
    e = 6
    switching = _switching_speeds(rng, e, horizon)
    flat = demo_v.mean() + 0.15 * rng.standard_normal((e, horizon))
    chatter = _switching_speeds(rng, e, horizon, lo=15, hi=30)
    pols = {"switching": switching, "flat": flat, "chatter": chatter}
    obs = {k: _obs_with(v, i, CHEETAH_OBS_DIM, rng) for k, v in pols.items()}
    return types.SimpleNamespace(ds=ds, demo_v=demo_v, v=pols, obs=obs, act=rng.uniform(-1, 1, (e, horizon, 6)))


def _speed(cheetah, name):
    m = np.ones(cheetah.v[name].shape, bool)
    return fidelity.speed_command(CHEETAH_SPEEDS, cheetah.demo_v, cheetah.ds.mask, cheetah.v[name], m)


def test_a_mode_averaging_policy_scores_clearly_worse_than_one_that_switches(cheetah):
    good, flat = _speed(cheetah, "switching"), _speed(cheetah, "flat")
    # Same mean speed (what a return-like number sees), very different distributions.
    assert flat["speed_mean"]["policy"] == pytest.approx(flat["speed_mean"]["demos"], abs=0.05)
    assert good["speed_wasserstein"] < 0.3
    assert flat["speed_wasserstein"] > 0.9
    assert flat["speed_wasserstein"] > 4 * good["speed_wasserstein"]
    # Time near each commanded speed: the flat policy sits at the middle one only.
    assert flat["time_near_command"]["policy"]["1.5"] == 0.0 and flat["time_near_command"]["policy"]["5"] == 0.0
    assert flat["time_near_command"]["policy"]["3"] > 0.95
    for c in ("1.5", "3", "5"):
        assert 0.15 < good["time_near_command"]["demos"][c] < 0.55  # the demos use every speed
        assert good["time_near_command"]["policy"][c] == pytest.approx(good["time_near_command"]["demos"][c], abs=0.12)
    assert good["time_near_command_l1"] < 0.25
    assert flat["time_near_command_l1"] > 1.0
    # Dwell times: the demos switch every 100-300 steps, the flat policy never.
    demo_dwell = good["dwell_steps"]["demos"]
    assert demo_dwell["count"] >= 8 and 130 < demo_dwell["median"] < 270
    assert good["dwell_steps"]["policy"]["count"] >= 4
    assert good["dwell_steps"]["policy"]["median"] == pytest.approx(demo_dwell["median"], rel=0.3)
    assert flat["dwell_steps"]["policy"] == {"count": 0, "mean": None, "median": None}
    assert flat["dwell_wasserstein"] is None
    assert good["dwell_wasserstein"] < 60


def test_switching_too_often_shows_in_the_dwell_times_not_the_speeds(cheetah):
    good, chatter = _speed(cheetah, "switching"), _speed(cheetah, "chatter")
    assert chatter["speed_wasserstein"] < 0.4  # the right speeds, the right amounts of time
    assert chatter["dwell_steps"]["policy"]["median"] < 35
    assert chatter["dwell_wasserstein"] > 100
    assert chatter["dwell_wasserstein"] > 3 * good["dwell_wasserstein"]


def test_speed_noise_spikes_shorter_than_min_run_are_not_switches(cheetah):
    v = cheetah.v["switching"].copy()
    spiky = v.copy()
    for t in range(37, v.shape[1], 61):  # a 3-step jump to another speed every 61 steps
        spiky[:, t:t + 3] = np.where(v[:, t:t + 3] < 4.0, 5.0, 1.5)
    m = np.ones(v.shape, bool)
    a = fidelity.speed_command(CHEETAH_SPEEDS, cheetah.demo_v, cheetah.ds.mask, v, m)
    b = fidelity.speed_command(CHEETAH_SPEEDS, cheetah.demo_v, cheetah.ds.mask, spiky, m)
    # Spikes at a switch move it by a few steps at most, none adds one.
    assert b["dwell_steps"]["policy"]["count"] == a["dwell_steps"]["policy"]["count"]
    assert b["dwell_steps"]["policy"]["median"] == pytest.approx(a["dwell_steps"]["policy"]["median"], abs=6)


def test_report_on_a_speed_task_reads_the_forward_velocity_column_per_seed(cheetah):
    seeds = np.stack([cheetah.obs["switching"], cheetah.obs["flat"]])  # [S=2, E, T, 17]
    mask = np.ones(seeds.shape[:3], bool)
    rep = fidelity.report("halfcheetah", cheetah.ds, _rollout(seeds, np.stack([cheetah.act] * 2), mask))
    assert rep["primary"] == "speed_wasserstein" == fidelity.primary("halfcheetah")
    good, flat = rep["per_seed"]
    # The numbers are the forward speeds' (the other columns are noise around 10).
    assert good["speed_mean"]["demos"] == pytest.approx(cheetah.demo_v.mean(), rel=1e-5)
    assert flat["speed_mean"]["policy"] == pytest.approx(cheetah.v["flat"].mean(), rel=1e-5)
    assert good["speed_wasserstein"] == pytest.approx(_speed(cheetah, "switching")["speed_wasserstein"], rel=1e-4)
    assert flat["speed_wasserstein"] > 4 * good["speed_wasserstein"]
    w = [good["speed_wasserstein"], flat["speed_wasserstein"]]
    assert rep["mean"]["speed_wasserstein"] == pytest.approx(np.mean(w))
    assert rep["std"]["speed_wasserstein"] == pytest.approx(np.std(w))
    assert rep["mean"]["time_near_command_l1"] > 0.5
    # The flat seed has no dwell times: the mean is over the seeds that have them.
    assert rep["mean"]["dwell_wasserstein"] == pytest.approx(good["dwell_wasserstein"])
    assert set(rep["mean"]) == {"speed_wasserstein", "time_near_command_l1", "dwell_wasserstein"}


def test_report_does_not_depend_on_the_order_of_the_seeds(cheetah):
    """A distance missing from the first seed (a flat policy has no dwell times) must still be
    averaged over the seeds that have it, as it is when the first seed has it."""
    act, order = np.stack([cheetah.act] * 2), ("switching", "flat")
    reps = [fidelity.report("halfcheetah", cheetah.ds,
                            _rollout(np.stack([cheetah.obs[k] for k in ks]), act, np.ones((2, 6, 1000), bool)))
            for ks in (order, order[::-1])]
    assert reps[0]["mean"].keys() == reps[1]["mean"].keys()
    for k in reps[0]["mean"]:
        assert reps[1]["mean"][k] == pytest.approx(reps[0]["mean"][k])
        assert reps[1]["std"][k] == pytest.approx(reps[0]["std"][k])


# ----------------------------------------------------------------------- rest/work
def _staged_actions(rng, segs, act_dim=7):
    """Actions of (stage, length) segments: stage 1 works (|a| ~ 0.5), stage 0 rests (a = 0)."""
    return np.concatenate([rng.uniform(-1, 1, (n, act_dim)) * stage for stage, n in segs])


def test_rest_work_known_answers():
    rng = np.random.default_rng(3)
    demo = _staged_actions(rng, [(1, 40), (0, 60), (1, 50), (0, 30), (1, 20)])  # 200 steps
    pol = _staged_actions(rng, [(0, 10), (1, 30), (0, 80), (1, 40), (0, 50), (1, 10)])  # 220 steps
    ones = lambda a: np.ones((1, len(a)), bool)  # noqa: E731
    r = fidelity.rest_work(demo[None], ones(demo), pol[None], ones(pol))
    assert r["rest_fraction"] == pytest.approx({"demos": 90 / 200, "policy": 140 / 220})
    assert r["rest_dwell_steps"]["demos"] == {"count": 2, "mean": 45.0, "median": 45.0}  # 60, 30
    assert r["work_dwell_steps"]["demos"] == {"count": 1, "mean": 50.0, "median": 50.0}
    assert r["rest_dwell_steps"]["policy"] == {"count": 2, "mean": 65.0, "median": 65.0}  # 80, 50 (10: first)
    assert r["work_dwell_steps"]["policy"] == {"count": 2, "mean": 35.0, "median": 35.0}  # 30, 40 (10: last)
    assert r["rest_dwell_wasserstein"] == pytest.approx(20.0)  # {80, 50} against {60, 30}
    assert r["work_dwell_wasserstein"] == pytest.approx(15.0)  # {30, 40} against {50}: (20 + 10) / 2


def test_rest_is_an_action_rms_below_the_threshold_and_padding_is_ignored():
    rng = np.random.default_rng(4)
    demo = _staged_actions(rng, [(1, 30), (0, 40), (1, 30)])[None]
    small = 0.5 * fidelity.REST_RMS  # a policy that 'rests' with a small but nonzero action
    pol = np.concatenate([np.full((30, 7), 0.5), np.full((40, 7), small), np.full((30, 7), 0.5),
                          np.zeros((50, 7))])[None]  # 50 padded steps of zeros: not rest
    p_mask = np.arange(150)[None] < 100
    r = fidelity.rest_work(demo, np.ones((1, 100), bool), pol, p_mask)
    assert r["rest_fraction"]["policy"] == pytest.approx(0.4)
    assert r["rest_dwell_steps"]["policy"]["count"] == 1 and r["rest_dwell_wasserstein"] == 0.0
    # Just above the threshold is work: no rest at all, so no rest dwell to compare.
    pol[0, 30:70] = 1.5 * fidelity.REST_RMS
    r = fidelity.rest_work(demo, np.ones((1, 100), bool), pol, p_mask)
    assert r["rest_fraction"]["policy"] == 0.0
    assert r["rest_dwell_steps"]["policy"]["count"] == 0 and r["rest_dwell_wasserstein"] is None


def test_report_on_a_staged_task_compares_rest_and_work():
    rng = np.random.default_rng(5)
    segs = [[(1, 40), (0, 60), (1, 50), (0, 30), (1, 20)], [(0, 25), (1, 70), (0, 45), (1, 60)]]
    demo_act = np.stack([_staged_actions(rng, s) for s in segs])  # [2, 200, 7]
    ds = Demonstrations.create(obs=rng.standard_normal((2, 200, 23)), act=demo_act, meta={"task": "pusher"})
    never_rests = rng.uniform(-1, 1, (1, 3, 200, 7))
    rep = fidelity.report("pusher", ds, _rollout(rng.standard_normal((1, 3, 200, 23)), never_rests,
                                                 np.ones((1, 3, 200), bool)))
    assert rep["primary"] == "rest_dwell_wasserstein"
    (r,) = rep["per_seed"]
    assert r["rest_fraction"] == pytest.approx({"demos": 160 / 400, "policy": 0.0})
    assert r["rest_dwell_steps"]["demos"] == {"count": 3, "mean": 45.0, "median": 45.0}  # 60, 30, 45
    assert r["rest_dwell_wasserstein"] is None and "rest_dwell_wasserstein" not in rep["mean"]
    # A policy that rests like the demos does: distance 0 on both dwell distributions.
    same = demo_act[None]
    rep = fidelity.report("pusher", ds, _rollout(rng.standard_normal((1, 2, 200, 23)), same, np.ones((1, 2, 200), bool)))
    assert rep["mean"] == pytest.approx({"rest_dwell_wasserstein": 0.0, "work_dwell_wasserstein": 0.0})


# ------------------------------------------------------------------------ biped gait
def _oscillation(period, steps, centre=0.0, amplitude=0.4, phase=0.5):
    """centre + amplitude sin(2 pi (t + phase) / period): crosses its centre every period / 2
    steps, never exactly on a step."""
    return centre + amplitude * np.sin(2 * np.pi * (np.arange(steps) + phase) / period)


def test_phase_durations_are_the_steps_between_centre_crossings():
    a = _oscillation(40, 400)[None]
    d = fidelity.phase_durations(a, np.ones(a.shape, bool), 0.0)
    assert d == [20] * 18  # crossings at t = 19, 39, ..., 379; the pieces before the first and after the last drop
    # The centre matters: about 0.4 sin(2 pi 4 / 40) the wave is above it for t + 0.5 in (4, 16)
    # (mod 40), so the crossings alternate 12 and 28 steps apart.
    d = fidelity.phase_durations(a, np.ones(a.shape, bool), 0.4 * np.sin(2 * np.pi * 4 / 40))
    assert d == [12, 28] * 9 + [12]
    # A one-step chatter across the centre is not a phase.
    x = np.array([1.0] * 10 + [-1.0] * 20 + [1.0, -1.0] + [-1.0] * 18 + [1.0] * 10)[None]
    d = fidelity.phase_durations(x, np.ones(x.shape, bool), 0.0)
    assert 1 not in d and d == [20, 19]
    # Padded steps are not looked at.
    b = np.concatenate([_oscillation(40, 200), np.full(100, 50.0) * (-1) ** np.arange(100)])[None]
    assert fidelity.phase_durations(b, np.arange(300)[None] < 200, 0.0) == [20] * 8
    assert fidelity.phase_durations(np.full((1, 50), 3.0), np.ones((1, 50), bool), 0.0) == []


def _biped_obs(rng, hip, steps):
    """[E, T, 40] biped observations with the left hip pitch `hip` [E, T] at its index; the
    other joints oscillate with other periods (a metric that read them would be off)."""
    obs = 0.1 * rng.standard_normal(hip.shape + (40,))
    for j in range(10, 20):
        obs[..., j] = _oscillation(17 + 3 * j, steps, centre=-0.2, amplitude=0.6)
    obs[..., fidelity.BIPED_LEFT_HIP_PITCH] = hip
    return obs


def test_report_on_the_biped_compares_gait_phase_durations():
    rng = np.random.default_rng(6)
    steps, nominal = 400, -0.36
    demo_hip = np.stack([_oscillation(40, steps, nominal), _oscillation(40, steps, nominal, phase=7.5)])
    ds = Demonstrations.create(obs=_biped_obs(rng, demo_hip, steps), act=rng.uniform(-1, 1, (2, steps, 10)),
                               meta={"task": "biped"})
    slow = np.stack([_oscillation(60, steps, nominal)] * 2)  # half cycles of 30 steps, not 20
    frozen = np.stack([_oscillation(40, steps, nominal + 1.0, amplitude=0.3)] * 2)  # never crosses the expert's centre
    rollout = _rollout(np.stack([_biped_obs(rng, slow, steps), _biped_obs(rng, frozen, steps)]),
                       rng.uniform(-1, 1, (2, 2, steps, 10)), np.ones((2, 2, steps), bool))
    rep = fidelity.report("biped", ds, rollout)
    assert rep["primary"] == "phase_wasserstein"
    slow_r, frozen_r = rep["per_seed"]
    assert slow_r["phase_steps"]["demos"] == {"count": 18 + 19, "mean": 20.0, "median": 20.0}  # crossings 19..379, 12..392
    assert slow_r["phase_steps"]["policy"]["median"] == 30.0
    assert slow_r["phase_wasserstein"] == pytest.approx(10.0)
    assert frozen_r["phase_steps"]["policy"]["count"] == 0 and frozen_r["phase_wasserstein"] is None
    assert rep["mean"] == pytest.approx({"phase_wasserstein": 10.0})


# ------------------------------------------------------------------- report's scope
def test_report_is_none_without_a_hidden_mechanism_or_without_trajectories(cheetah):
    rng = np.random.default_rng(7)
    ds = Demonstrations.create(obs=rng.standard_normal((2, 50, 4)), act=rng.standard_normal((2, 50, 2)))
    rollout = _rollout(rng.standard_normal((1, 2, 50, 4)), rng.standard_normal((1, 2, 50, 2)), np.ones((1, 2, 50), bool))
    for task in ("patrol", "cue", "pointmass"):
        assert fidelity.report(task, ds, rollout) is None
        assert fidelity.primary(task) is None
    assert fidelity.report("halfcheetah", cheetah.ds, None) is None
    from envs import Rollout

    returns_only = Rollout(returns=np.zeros((1, 2)), lengths=np.full((1, 2), 50))
    assert fidelity.report("halfcheetah", cheetah.ds, returns_only) is None


def test_every_task_with_a_hidden_mechanism_has_its_metric():
    import envs
    from envs import commands

    assert set(commands.SPEEDS) | {"biped"} == set(fidelity.FORWARD_VELOCITY_INDEX)
    assert {fidelity.primary(t) for t in commands.SPEEDS} == {"speed_wasserstein"}
    assert {fidelity.primary(t) for t in commands.STAGED} == {"rest_dwell_wasserstein"}
    assert fidelity.primary("biped") == "phase_wasserstein"
    hidden = set(commands.SPEEDS) | set(commands.STAGED) | {"biped"}
    assert hidden == set(envs.NAMES)  # Table 2's nine tasks all have a fidelity number


# -------------------------------------------------------- observation layout checks
_BRAX_ASSETS = {"ant": "ant.xml", "halfcheetah": "half_cheetah.xml", "hopper": "hopper.xml",
                "walker2d": "walker2d.xml", "humanoid": "humanoid.xml", "swimmer": "swimmer.xml"}


def _model(task):
    from etils import epath

    return mujoco.MjModel.from_xml_path(str(epath.resource_path("brax") / "envs/assets" / _BRAX_ASSETS[task]))


def _horizontal_root_positions(m):
    """How many leading qpos entries are the root's horizontal position, which Brax's
    exclude_current_positions_from_observation drops: x and y of a free joint, or the
    leading slide joints along horizontal axes (a planar robot's rootx, the swimmer's x, y)."""
    if m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE:
        return 2
    n = 0
    while n < m.njnt and m.jnt_type[n] == mujoco.mjtJoint.mjJNT_SLIDE and m.jnt_axis[n][2] == 0.0:
        n += 1
    return n


@pytest.mark.parametrize("task", sorted(_BRAX_ASSETS))
def test_forward_velocity_index_is_qvel0_after_the_kept_positions(task):
    """Cheap cousin of the env check below: Brax's obs are qpos minus the excluded root x (, y)
    entries, then qvel, so qvel[0], the root's world x velocity, sits at nq - excluded."""
    m = _model(task)
    # qvel[0] is the forward (x) velocity of the root: a free joint's linear x, or a slide along x.
    assert m.jnt_dofadr[0] == 0
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE or (
        m.jnt_type[0] == mujoco.mjtJoint.mjJNT_SLIDE and tuple(m.jnt_axis[0]) == (1.0, 0.0, 0.0))
    excluded = {"ant": 2, "humanoid": 2, "swimmer": 2, "halfcheetah": 1, "hopper": 1, "walker2d": 1}[task]
    assert _horizontal_root_positions(m) == excluded
    assert fidelity.FORWARD_VELOCITY_INDEX[task] == m.nq - excluded


@pytest.fixture(scope="module")
def speed_envs():
    import envs
    from envs import commands

    return {task: envs.make(task) for task in commands.SPEEDS}


@pytest.mark.parametrize("task", sorted(_BRAX_ASSETS))
def test_forward_velocity_index_is_where_the_env_puts_qvel0(task, speed_envs):
    """The envs' own observation function, on a hand-made state: changing qvel[0] changes
    exactly obs[FORWARD_VELOCITY_INDEX], by the same amount (no MJX step, no compiled env)."""
    import jax
    import jax.numpy as jnp
    from brax import base

    env = speed_envs[task]
    assert env._exclude_current_positions_from_observation  # what make() builds (and the demos record)
    sys = env.sys
    nq, nv, nl = sys.q_size(), sys.qd_size(), sys.num_links()
    assert nq == _model(task).nq

    def obs(qd):
        q = jnp.zeros(nq).at[3].set(1.0) if task in ("ant", "humanoid") else jnp.zeros(nq)  # unit quaternion
        state = types.SimpleNamespace(
            q=q, qd=qd, x=base.Transform.create(pos=jnp.zeros((nl, 3)), rot=jnp.tile(jnp.array([1.0, 0, 0, 0]), (nl, 1))),
            xd=base.Motion.create(vel=jnp.zeros((nl, 3)), ang=jnp.zeros((nl, 3))))
        return env._get_obs(state, jnp.zeros(sys.act_size())) if task == "humanoid" else env._get_obs(state)

    f = jax.jit(obs)  # the observation function only: eager, humanoid's takes ~5 s on the CPU
    qd = jnp.full(nv, 0.3)
    base_obs, moved = np.asarray(f(qd)), np.asarray(f(qd.at[0].set(1.7)))
    changed = np.flatnonzero(moved != base_obs)
    assert changed.tolist() == [fidelity.FORWARD_VELOCITY_INDEX[task]]
    assert moved[changed[0]] == pytest.approx(1.7) and base_obs[changed[0]] == pytest.approx(0.3)


def test_the_speed_command_keeps_the_task_observation_as_its_prefix():
    """The expert's observation appends the command's one-hot; the demos drop that tail, so
    the task's indices hold in both."""
    import jax.numpy as jnp

    from envs import commands

    wrapper = commands.SpeedCommand(types.SimpleNamespace(), CHEETAH_SPEEDS)
    task_obs = jnp.arange(17.0) + 0.5
    full = np.asarray(wrapper._obs(task_obs, 2))
    assert full[:17].tolist() == np.asarray(task_obs).tolist()
    assert full[17:].tolist() == [0.0, 0.0, 1.0]


@pytest.fixture(scope="module")
def biped_env():
    from envs import biped

    return biped.Biped()


def _biped_data(qpos, qvel):
    import jax.numpy as jnp

    return types.SimpleNamespace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))


def test_biped_indices_match_its_observation(biped_env):
    from envs import biped

    m = biped_env.mj_model
    assert fidelity.BIPED_LEFT_HIP_PITCH == biped.OBS_LAYOUT["joint_pos"][0] + biped.JOINTS.index("left_hip_pitch")
    assert fidelity.FORWARD_VELOCITY_INDEX["biped"] == biped.OBS_LAYOUT["base_linvel"][0]
    # The left hip pitch joint's qpos lands at obs[BIPED_LEFT_HIP_PITCH].
    adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "left_hip_pitch")]
    qpos = np.zeros(m.nq)
    qpos[2], qpos[3] = 0.68, 1.0  # height, unit quaternion
    qpos[7:] = 0.01 * np.arange(10)
    qpos[adr] = -0.77
    obs = np.asarray(biped_env._get_obs(_biped_data(qpos, np.zeros(m.nv)), np.zeros(10)))
    assert obs.shape == (biped.OBS_SIZE,)
    assert np.flatnonzero(np.isclose(obs, -0.77)).tolist() == [fidelity.BIPED_LEFT_HIP_PITCH]
    # Forward velocity in the pelvis frame: a pelvis yawed by 90 degrees moving along world +y
    # walks forward; one facing +x moving along +y walks sideways.
    i = fidelity.FORWARD_VELOCITY_INDEX["biped"]
    yaw90 = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]
    qvel = np.zeros(m.nv)
    qvel[:3] = (0.0, 1.3, 0.0)
    qpos[3:7] = yaw90
    obs = np.asarray(biped_env._get_obs(_biped_data(qpos, qvel), np.zeros(10)))
    assert obs[i] == pytest.approx(1.3, abs=1e-5) and obs[i + 1] == pytest.approx(0.0, abs=1e-5)
    qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    obs = np.asarray(biped_env._get_obs(_biped_data(qpos, qvel), np.zeros(10)))
    assert obs[i] == pytest.approx(0.0, abs=1e-5) and obs[i + 1] == pytest.approx(1.3, abs=1e-5)
