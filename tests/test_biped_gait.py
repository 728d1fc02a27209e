"""envs.biped_gait: the biped's gait numbers (falls, speed, Table 1 ranges, the torque asked), on hand-made
records and a short MJX rollout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import biped, biped_gait


def _rec(episodes=2, steps=5):
    rec = {"torque": np.zeros((episodes, steps, 10)), "torque_demand": np.zeros((episodes, steps, 10)),
           "contact_force": np.zeros((episodes, steps, 2, 3)),
           "foot_pos": np.tile(np.array([0.0, 0.0, -0.63]), (episodes, steps, 2, 1)),
           "v_x": np.zeros((episodes, steps)), "v_forward": np.full((episodes, steps), 0.5), "height": np.full((episodes, steps), 0.68),
           "sole_z": np.zeros((episodes, steps, 2)), "x": np.tile(np.arange(steps) * 0.01, (episodes, 1)),
           "alive": np.ones((episodes, steps), bool), "option": np.full((episodes, steps), -1)}
    return rec


def test_table1_ranges_per_quantity():
    rec = _rec()
    assert biped_gait.table1_ok(rec["torque"], rec["contact_force"], rec["foot_pos"]).all()
    torque = rec["torque"].copy()
    torque[0, 1, 0] = 28.5  # hip yaw limit 28 N*m
    torque[0, 2, 2] = 59.0  # hip pitch limit 60 N*m: fine
    force = rec["contact_force"].copy()
    force[1, 3, 0, 2] = 401.0  # normal force above 400 N
    foot = rec["foot_pos"].copy()
    foot[1, 4, 1, 2] = -0.58  # above the box's top, -0.59
    ok = biped_gait.table1_ok(torque, force, foot)
    assert ok.sum() == ok.size - 3 and not ok[0, 1] and ok[0, 2] and not ok[1, 3] and not ok[1, 4]


def test_summary_counts_falls_speed_and_only_alive_steps():
    rec = _rec()
    rec["alive"][1, 3:] = False  # episode 1 fell after 3 steps...
    rec["torque"][1, 4, 0] = 100.0  # ...so this violation after the fall does not count
    rec["v_forward"][1, 3:] = 9.0  # ...nor its speed after the fall
    rec["v_forward"][0, 0] = 1.0
    s = biped_gait.summarize(rec, reference_speed=0.25)
    assert s["fall_free_fraction"] == 0.5 and s["mean_steps_alive"] == 4.0
    # speed: the pelvis-frame forward velocity (obs[4], the demos' definition) over alive steps
    assert s["mean_speed"] == pytest.approx(((1.0 + 4 * 0.5) / 5 + 0.5) / 2)
    assert s["mean_speed_ratio"] == pytest.approx(s["mean_speed"] / 0.25)
    # world-x progress: 4 steps x 0.01 m over 5 x 0.02 s, and 2 x 0.01 m over 3 x 0.02 s
    assert s["mean_progress_speed"] == pytest.approx((0.04 / 0.1 + 0.02 / 0.06) / 2)
    assert s["table1_within_fraction"] == 1.0
    assert s["torque_demand_within_fraction"] == 1.0


def test_torque_demand_beyond_a_limit_counts_on_alive_steps_only():
    rec = _rec()
    rec["alive"][1, 3:] = False
    rec["torque_demand"][0, 2, 4] = -28.5  # left ankle limit 28 N*m: asked beyond it
    rec["torque_demand"][0, 3, 2] = 59.0  # hip pitch 60: fine
    rec["torque_demand"][1, 4, 0] = 100.0  # after the fall
    s = biped_gait.summarize(rec, reference_speed=0.25)
    assert s["torque_demand_within_fraction"] == pytest.approx(1 - 1 / 8)  # 5 + 3 alive steps
    assert s["table1_within_fraction"] == 1.0  # the applied (clipped) torques are within


@pytest.mark.slow
def test_record_a_standing_policy_in_mjx(tmp_path):
    env = biped.Biped(episode_length=11)

    def stand(params, carry, obs, key):
        return jnp.zeros(10) + params, carry

    rec = biped_gait.record(env, stand, None, jnp.zeros(2), jax.random.PRNGKey(0), episodes=2, steps=6,
                            batched_params=True)
    assert rec["alive"].shape == (2, 2, 6) and rec["torque"].shape == (2, 2, 6, 10) and rec["alive"].all()
    assert (rec["option"] == -1).all() and rec["torque_demand"].shape == (2, 2, 6, 10)
    # the recorded forward speed is the observation's: what the demos' expert speed is measured in
    assert rec["v_forward"].shape == (2, 2, 6)
    s = biped_gait.summarize(jax.tree.map(lambda x: x[0], rec), 0.5)
    assert s["fall_free_fraction"] == 1.0 and abs(s["mean_speed"]) < 0.2  # standing, not walking
    biped_gait.plot(jax.tree.map(lambda x: x[0], rec), str(tmp_path / "g.png"))
    assert (tmp_path / "g.png").stat().st_size > 0


@pytest.mark.slow
def test_a_recorder_compiles_once_for_params_of_the_same_shapes():
    env = biped.Biped(episode_length=11)
    traces = []

    def lean(params, carry, obs, key):
        traces.append(1)  # runs only while jax traces the program
        return jnp.zeros(10) + params, carry

    recorder = biped_gait.make_recorder(env, lean, None, episodes=2, steps=3)
    a = recorder(jnp.zeros((), jnp.float32), jax.random.PRNGKey(0))
    first = len(traces)  # lax.scan may trace its body more than once
    b = recorder(jnp.asarray(0.5, jnp.float32), jax.random.PRNGKey(0))
    assert first >= 1 and len(traces) == first
    assert a["torque"].shape == (2, 3, 10) and not np.allclose(a["torque"], b["torque"])  # params do reach it
