"""The experts' bars on hand-made rollouts: which steps count for command tracking, and the verdict."""

import numpy as np

from experiments import expert_bars as B


def test_steps_since_switch_restarts_at_each_change():
    cmd = np.array([[1.0, 1.0, 1.0, 2.0, 2.0, 1.0]])
    np.testing.assert_array_equal(B.steps_since_switch(cmd), [[0, 1, 2, 0, 1, 0]])


def _episode(speeds, segment, settle_error=0.0, scale=1.0):
    """Commands held for `segment` steps in turn; the robot at scale * command, except for
    `settle_error` added in the first B.SETTLE steps of each segment."""
    cmd = np.repeat(np.asarray(speeds, float), segment)[None]
    vel = scale * cmd.copy()
    vel[B.steps_since_switch(cmd) < B.SETTLE] += settle_error
    return vel, cmd, np.ones_like(cmd, bool)


def test_tracking_passes_within_twenty_percent_and_ignores_the_settling_steps():
    vel, cmd, mask = _episode((0.5, 1.0, 1.5), 200, settle_error=-5.0, scale=1.15)
    rows = B.tracking(vel, cmd, mask, (0.5, 1.0, 1.5))
    assert all(r["pass"] for r in rows.values())
    assert rows["1"]["steps"] == 200 - B.SETTLE and abs(rows["1"]["relative_error"] - 0.15) < 1e-6


def test_tracking_fails_beyond_twenty_percent_or_without_steps():
    vel, cmd, mask = _episode((0.5, 1.0), 200, scale=0.75)
    assert not any(r["pass"] for r in B.tracking(vel, cmd, mask, (0.5, 1.0)).values())
    rows = B.tracking(*_episode((0.5,), 200), (0.5, 2.0))  # 2.0 never commanded
    assert rows["0.5"]["pass"] and not rows["2"]["pass"] and rows["2"]["steps"] == 0


def test_dead_steps_do_not_count():
    vel, cmd, mask = _episode((1.0,), 300)
    vel[:, 150:] = 0.0  # fallen and frozen after step 150
    mask[:, 150:] = False
    assert B.tracking(vel, cmd, mask, (1.0,))["1"]["pass"]


def test_report_rows_say_the_verdict_and_the_measured_throughput(tmp_path):
    import json

    card = {"task": "hopper", "trainer": "sac", "env_steps": 500_000, "sac": {"num_timesteps": 1_000_000},
            "pieces": [{"env_steps_start": 0, "env_steps_end": 500_000, "wall_s": 300.0, "first_eval_wall_s": 100.0,
                        "device": "NVIDIA H200", "gpu_sharing": "mps"}],
            "bars": {"env_steps": 500_000, "pass": False, "full_length_fraction": 0.9, "task_return": {"mean": 10.0, "std": 1.0},
                     "tracking": {"per_command": {"1": {"mean_speed": 0.5}}}, "measured": {"date": "d", "device": "cpu"}}}
    (tmp_path / "hopper.json").write_text(json.dumps(card))
    (tmp_path / "pusher.json").write_text(json.dumps({"task": "pusher", "env_steps": 10, "pieces": []}))
    B.write_report(tmp_path, tmp_path / "experts.md")
    rows = {line.split(" | ")[0][2:]: line for line in (tmp_path / "experts.md").read_text().splitlines()
            if line.startswith("| hopper") or line.startswith("| pusher")}
    assert "0.50M of 1.00M | below its bar | 90% | 1: 0.50 | 10 ± 1 | d cpu | 2k (NVIDIA H200, mps)" in rows["hopper"]
    assert "not measured" in rows["pusher"]


def test_bars_of_other_parameters_than_the_cards_are_not_its_verdict(tmp_path):
    """A run trained on after its bars were measured carries the old bars on its card: they are
    named as old, never shown as the expert's verdict."""
    import json

    bars = {"env_steps": 100, "pass": True, "full_length_fraction": 1.0, "task_return": {"mean": 1.0, "std": 0.0}}
    card = {"task": "ant", "env_steps": 200, "pieces": [], "bars": bars}
    assert B.current(card) is None and B.current({**card, "env_steps": 100}) == bars
    (tmp_path / "ant.json").write_text(json.dumps(card))
    B.write_report(tmp_path, tmp_path / "experts.md")
    row = next(x for x in (tmp_path / "experts.md").read_text().splitlines() if x.startswith("| ant"))
    assert "not measured at these steps (pass at 0.00M)" in row and "| pass |" not in row
