"""`python -m spffo_jax.experiment`: fit, evaluate in the MJX env, summary and figures."""

import json

import numpy as np
import pytest

from experiments import make_demos
from spffo_jax import data as D
from spffo_jax import experiment


@pytest.fixture(scope="module")
def biped_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    traj = make_demos.biped_trajectories(4, 30, seed=0, markov=False)
    ds = D.Demonstrations.create(traj["obs"], traj["act"], traj["mask"], traj["mode"].astype(np.int8),
                                 traj["reward"], {"task": "biped"})
    ds.save(root / "biped.npz")
    supp = make_demos.biped_trajectories(3, 30, seed=1, markov=False, noise=0.3)  # imperfect: for ISW-BC, DVL
    D.Demonstrations.create(supp["obs"], supp["act"], supp["mask"], supp["mode"].astype(np.int8), supp["reward"],
                            {"task": "biped"}).save(root / "biped_supp.npz")
    (root / "biped.json").write_text(json.dumps({"demos": {"expert_return_mean": 30.0}, "random_return_mean": -100.0}))
    return root / "biped.npz"


@pytest.fixture(scope="module")
def run(biped_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    code = experiment.main(["--task", "biped", "--data", str(biped_demos), "--max-epochs", "20", "--eval-every", "10",
                            "--eval-every-epochs", "10", "--eval-episodes", "2", "--episode-length", "20",
                            "--seeds", "0", "1", "--out", str(out), "--no-progress", "--gait-episodes", "3"])
    assert code == 0
    return out


def test_summary_has_returns_scores_and_recovery(run):
    s = json.loads((run / "summary.json").read_text())
    for name in ("deterministic", "marginal", "stochastic"):
        r = s[f"return_{name}"]
        assert len(r["per_seed"]) == 2 and np.all(np.isfinite(r["per_seed"])) and r["episodes_per_seed"] == 2
        expected = (np.mean(r["per_seed"]) - (-100.0)) / (30.0 - (-100.0))
        assert s[f"normalized_score_{name}"]["mean"] == pytest.approx(expected, rel=1e-5)
    assert s["task"] == "biped" and s["method"] == "SPFFO" and s["option_accuracy"] is not None
    assert np.isfinite(s["heldout_log_likelihood_per_step"]["mean"])
    gait = s["gait"]  # the biped's gait report: per seed, 3 episodes of the evaluation horizon
    assert gait["episodes_per_seed"] == 3 and gait["seconds"] == pytest.approx(20 * 0.02)
    for key in ("fall_free_fraction", "table1_within_fraction"):
        assert len(gait[key]["per_seed"]) == 2 and all(0 <= v <= 1 for v in gait[key]["per_seed"])
    assert all(0 < v <= 20 for v in gait["mean_steps_alive"]["per_seed"]) and np.isfinite(gait["expert_speed"])
    assert (run / "fig4_biped_walk.png").stat().st_size > 0
    assert (run / "biped_walk.gif").read_bytes()[:3] == b"GIF"
    # the option-marginal variant gets a gait report (and figure) of its own
    assert s["gait_marginal"]["variant"] == "marginal" and len(s["gait_marginal"]["fall_free_fraction"]["per_seed"]) == 2
    assert (run / "fig4_biped_walk_marginal.png").stat().st_size > 0


def test_evaluations_between_chunks_and_figures(run):
    rows = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [10, 20]
    assert all(len(r["deterministic_return_per_seed"]) == 2 for r in rows)
    for name in ("eval.png", "curves.png", "options.png", "model.msgpack", "metrics.jsonl"):
        assert (run / name).stat().st_size > 0
    # The biped fits with Table 1's constraints by default; their multipliers and violation
    # rates are logged every epoch.
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 2 * 20
    for row in metrics:
        for name in ("torque", "foot_box", "contact"):
            assert np.all(np.asarray(row[f"multiplier/{name}"]) >= 0)
            assert 0 <= np.min(row[f"violation/{name}"]) <= np.max(row[f"violation/{name}"]) <= 1
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["task_constraints"] == ["torque", "foot_box", "contact"]
    assert config["config"]["head_smoothing"] == experiment.BIPED_HEAD_SMOOTHING == 0.5  # the biped's default
    assert config["config"]["train_window"] == experiment.BIPED_TRAIN_WINDOW == 100  # likewise


def test_bad_inputs_exit_2_and_write_nothing(biped_demos, tmp_path, capsys):
    assert experiment.main(["--task", "reacher", "--out", str(tmp_path / "a")]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert experiment.main(["--task", "hopper", "--data", str(biped_demos), "--out", str(tmp_path / "b")]) == 2
    assert "biped" in capsys.readouterr().err
    assert experiment.main(["--task", "biped", "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "c")]) == 2
    assert "make demos" in capsys.readouterr().err
    assert experiment.main(["--task", "biped", "--method", "iswbc", "--data", str(biped_demos), "--supplementary",
                            str(tmp_path / "none_supp.npz"), "--out", str(tmp_path / "d")]) == 2
    assert "make_supplementary" in capsys.readouterr().err
    for bad, says in (('{"num_env": 4}', "num_env not a field"), ("[4]", "JSON object"), ("{num_envs", "not JSON"),
                      ('{"num_envs": 0}', "num_envs")):
        assert experiment.main(["--task", "biped", "--method", "option_gail", "--data", str(biped_demos),
                                "--baseline-config", bad, "--out", str(tmp_path / "e")]) == 2
        assert says in capsys.readouterr().err
    assert experiment.main(["--task", "biped", "--data", str(biped_demos), "--baseline-config", "{}",
                            "--out", str(tmp_path / "f")]) == 2
    assert "for the baselines" in capsys.readouterr().err
    assert experiment.main(["--task", "biped", "--data", str(biped_demos), "--train-window", "-1",
                            "--out", str(tmp_path / "g")]) == 2
    assert "--train-window must be" in capsys.readouterr().err
    assert experiment.main(["--task", "biped", "--method", "dvl", "--data", str(biped_demos), "--train-window", "50",
                            "--out", str(tmp_path / "h")]) == 2
    assert "DVL does not train on batches of demonstrations" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_rerun_needs_resume_and_resume_continues(run, biped_demos):
    common = ["--task", "biped", "--data", str(biped_demos), "--eval-every", "10", "--eval-every-epochs", "10",
              "--eval-episodes", "2", "--episode-length", "20", "--seeds", "0", "1", "--out", str(run), "--no-progress",
              "--gait-episodes", "0"]
    assert experiment.main(common + ["--max-epochs", "20"]) == 2  # a run is there: no silent overwrite
    assert experiment.main(common + ["--max-epochs", "30", "--resume"]) == 0
    rows = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [10, 20, 30]


@pytest.mark.parametrize("method,name", [("bc", "BC"), ("pffo", "PFFO K=2"), ("spffo_plain", "SPFFO (plain EM) K=2"),
                                         ("hips", "HIPS"), ("iswbc", "ISW-BC"), ("dvl", "DVL")])
def test_baselines_run_through_the_same_pipeline(biped_demos, tmp_path, method, name):
    out = tmp_path / method
    assert experiment.main(["--task", "biped", "--method", method, "--options", "2", "--data", str(biped_demos), "--max-epochs", "20",
                            "--eval-every", "10", "--eval-every-epochs", "10", "--eval-episodes", "2",
                            "--episode-length", "20", "--seeds", "0", "1", "--out", str(out), "--no-progress",
                            "--gait-episodes", "0"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == name and "gait" not in s and len(s["return_deterministic"]["per_seed"]) == 2
    if method in ("bc", "iswbc", "dvl"):  # Markov: no options to recover, no option sampling
        assert s["option_accuracy"] is None and "return_stochastic" not in s
    else:  # HIPS's segment codes are scored as options; it has no stochastic variant
        assert 0 <= s["option_accuracy"]["mean"] <= 1 and ("return_stochastic" in s) == (method != "hips")
    assert [json.loads(x)["epoch"] for x in (out / "eval.jsonl").read_text().splitlines()] == [10, 20]
    config = json.loads((out / "config.json").read_text())
    if method == "spffo_plain":  # the ablation: no Lagrangian constraints at all, even on the biped
        cfg = config["config"]
        assert cfg["task_constraints"] == [] and cfg["min_usage"] is None and cfg["train_window"] == 100
    else:  # the biped's training pieces where the batches are demonstrations; whole ones for the unions
        assert config["baseline_config"]["train_window"] == (None if method in ("iswbc", "dvl") else 100)


def test_option_gail_runs_online_through_the_same_pipeline(biped_demos, tmp_path):
    # Online: --max-epochs counts training iterations in the env; a tiny sampler keeps it cheap.
    out = tmp_path / "og"
    assert experiment.main(["--task", "biped", "--method", "option_gail", "--options", "2", "--data", str(biped_demos),
                            "--max-epochs", "2", "--eval-every", "1", "--eval-every-epochs", "1", "--eval-episodes", "2",
                            "--episode-length", "20", "--seeds", "0", "--out", str(out), "--no-progress",
                            "--gait-episodes", "0", "--baseline-config",
                            '{"num_envs": 2, "rollout_length": 8, "batch_size": 8, "pretrain_epochs": 2}']) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "Option-GAIL K=2" and s["epochs_run"] == 2
    cfg = json.loads((out / "config.json").read_text())["baseline_config"]
    assert cfg["num_envs"] == 2 and cfg["rollout_length"] == 8 and cfg["num_options"] == 2
    assert 0 <= s["option_accuracy"]["mean"] <= 1 and np.isfinite(s["return_stochastic"]["mean"])
    assert [json.loads(x)["epoch"] for x in (out / "eval.jsonl").read_text().splitlines()] == [1, 2]


def test_method_names_and_the_plain_ablation_refuses_constraints(biped_demos, tmp_path, capsys):
    assert experiment.method_name("spffo", 4) == "SPFFO" and experiment.method_name("spffo", 8) == "SPFFO K=8"
    assert experiment.method_name("bc", 8) == "BC"  # BC has no options
    assert experiment.main(["--task", "biped", "--method", "spffo_plain", "--physics-constraints",
                            "--data", str(biped_demos), "--out", str(tmp_path / "x")]) == 2
    assert "spffo_plain" in capsys.readouterr().err and not (tmp_path / "x").exists()
