"""`spffo experiment`: resolve -> fit -> evaluate -> write, on a cheap MJX task (a point mass)
for every method, and (slow) on the biped with its constraints and gait report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from spffo_jax import data as D
from spffo_jax.pipeline import experiment, methods

TASK = "patrol"  # a point mass in MJX: compiles in seconds, unlike the biped
COMMON = ["--task", TASK, "--max-epochs", "20", "--eval-every", "10", "--eval-every-epochs", "10",
          "--eval-episodes", "2", "--episode-length", "15", "--no-progress", "--restarts", "1"]


def _demos(num, horizon, seed, env):
    """Smooth random demos of the env's sizes with a two-valued hidden mode (the pipeline, not the skill)."""
    rng = np.random.default_rng(seed)
    mode = (np.arange(horizon)[None, :] // 5 + rng.integers(0, 2, (num, 1))) % 2
    obs = np.cumsum(0.05 * rng.standard_normal((num, horizon, env.observation_size)), axis=1).astype(np.float32)
    act = (np.where(mode[..., None] == 0, 0.5, -0.5) + 0.1 * rng.standard_normal((num, horizon, env.action_size)))
    return D.Demonstrations.create(obs, np.clip(act, -1, 1).astype(np.float32), np.ones((num, horizon), bool),
                                   mode.astype(np.int8), np.zeros((num, horizon), np.float32), {"task": TASK})


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    env = envs.make(TASK)
    _demos(6, 24, 0, env).save(root / f"{TASK}.npz")
    _demos(4, 24, 1, env).save(root / f"{TASK}_supp.npz")  # imperfect demos: for ISW-BC, DVL
    (root / f"{TASK}.json").write_text(json.dumps({"demos": {"expert_return_mean": 30.0}, "random_return_mean": -100.0}))
    return root / f"{TASK}.npz"


@pytest.fixture(scope="module")
def run(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    assert experiment.main(COMMON + ["--data", str(demos), "--seeds", "0", "1", "--out", str(out)]) == 0
    return out


def test_summary_has_returns_scores_recovery_and_provenance(run):
    s = json.loads((run / "summary.json").read_text())
    for name in ("deterministic", "marginal", "stochastic"):
        r = s[f"return_{name}"]
        assert len(r["per_seed"]) == 2 and np.all(np.isfinite(r["per_seed"])) and r["episodes_per_seed"] == 2
        expected = (np.mean(r["per_seed"]) - (-100.0)) / (30.0 - (-100.0))
        assert s[f"normalized_score_{name}"]["mean"] == pytest.approx(expected, rel=1e-5)
    assert s["task"] == TASK and s["method"] == "SPFFO" and s["method_key"] == "spffo"
    assert 0 <= s["option_accuracy"]["mean"] <= 1 and np.isfinite(s["heldout_log_likelihood_per_step"]["mean"])
    assert s["seeds"] == [0, 1] and [r["seed"] for r in s["per_seed"]] == [0, 1] and s["restarts"] == 1
    for key in ("commit", "device", "date", "run"):  # every stored result names its run, device and commit
        assert s[key], key
    assert "gait" not in s  # the biped's report only
    # Where the time went: every phase timed, together nearly the whole run.
    phases = s["phases_s"]
    assert {"resolve_s", "before_loop_s", "compile_s", "evaluations_during_fit_s", "training_s", "fit_summary_s",
            "final_evaluation_s", "model_and_figures_s"} <= set(phases) and min(phases.values()) >= 0
    timed = sum(phases.values()) - phases["resolve_s"]
    assert 0.8 * s["wall_time_s"] <= timed <= s["wall_time_s"] + 0.01
    # A staged task also scores success: per seed the fraction of its episodes that met the goal.
    sr = s["success_deterministic"]
    assert len(sr["per_seed"]) == 2 and sr["episodes_per_seed"] == 2
    assert all(x in (0.0, 0.5, 1.0) for x in sr["per_seed"])


def test_the_run_names_its_demos_and_is_one_row_of_the_run_store(run, demos):
    from spffo_jax.reporting import cells, store

    s = json.loads((run / "summary.json").read_text())
    assert s["data_sha256"] == D.checksums(demos) and len(s["normalized_score_deterministic"]["per_seed"]) == 2
    row = store.validate(cells.row_from_run(run))
    assert (row["method"], row["task"], row["seeds"], row["episodes"]) == ("spffo", TASK, [0, 1], 2)
    assert row["settings"]["max_epochs"] == 20 and row["settings"]["restarts"] == 1 and row["data"] == s["data_sha256"]
    assert row["values"]["return"] == s["return_deterministic"]["per_seed"]
    assert row["values"]["success"] == s["success_deterministic"]["per_seed"] and row["commit"] == s["commit"]


def test_evaluations_between_chunks_and_files(run):
    rows = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [10, 20]
    assert all(len(r["deterministic_return_per_seed"]) == 2 for r in rows)
    for name in ("eval.png", "curves.png", "options.png", "model.msgpack", "metrics.jsonl"):
        assert (run / name).stat().st_size > 0
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 2 * 20 and {m["restart"] for m in metrics} == {0}
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == "spffo" and config["config"]["num_options"] == 4 and config["seeds"] == [0, 1]


def test_bad_inputs_exit_2_and_write_nothing(demos, tmp_path, capsys):
    def main(*argv):
        return experiment.main(list(argv) + ["--out", str(tmp_path / "x")])

    assert main("--task", "reacher") == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'reacher'" in err and "biped" in err  # names the valid tasks
    assert main("--task", "hopper", "--data", str(demos)) == 2
    assert TASK in capsys.readouterr().err
    assert main("--task", TASK, "--data", str(tmp_path / "none.npz")) == 2
    assert "none.npz" in capsys.readouterr().err
    assert main("--task", TASK, "--method", "iswbc", "--data", str(demos), "--supplementary",
                str(tmp_path / "none_supp.npz")) == 2
    assert "make_supplementary" in capsys.readouterr().err
    for bad, says in (('{"num_env": 4}', "num_env: not a field"), ("[4]", "JSON object"), ("{num_envs", "not JSON"),
                      ('{"num_envs": 0}', "num_envs")):
        assert main("--task", TASK, "--method", "option_gail", "--data", str(demos), "--baseline-config", bad) == 2
        assert says in capsys.readouterr().err
    assert main("--task", TASK, "--data", str(demos), "--baseline-config", '{"nope": 1}') == 2
    assert "nope: not a field of SPFFO's Config" in capsys.readouterr().err
    (tmp_path / "fields.json").write_text('{"nope": 1}')  # @FILE: the same fields, read from a file
    assert main("--task", TASK, "--data", str(demos), "--baseline-config", f"@{tmp_path / 'fields.json'}") == 2
    assert "nope: not a field of SPFFO's Config" in capsys.readouterr().err
    (tmp_path / "fields.json").unlink()  # the test's own file: what is left below is what the runs wrote
    assert main("--task", TASK, "--data", str(demos), "--baseline-config", f"@{tmp_path / 'no.json'}") == 2
    assert "no.json: No such file" in capsys.readouterr().err
    assert main("--task", TASK, "--data", str(demos), "--train-window", "-1") == 2
    assert "--train-window must be" in capsys.readouterr().err
    assert main("--task", TASK, "--method", "dvl", "--data", str(demos), "--train-window", "50") == 2
    assert "DVL does not train on batches of demonstrations" in capsys.readouterr().err
    assert main("--task", TASK, "--method", "bc", "--data", str(demos), "--hidden", "8") == 2
    assert "--hidden is SPFFO's" in capsys.readouterr().err
    assert main("--task", TASK, "--method", "spffo_plain", "--physics-constraints", "on", "--data", str(demos)) == 2
    assert "spffo_plain" in capsys.readouterr().err
    assert main("--task", TASK, "--data", str(demos), "--physics-constraints", "on") == 2
    assert "other tasks have none" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_resume_checks_the_settings_and_continues(demos, tmp_path, capsys):
    out = tmp_path / "r"
    base = COMMON + ["--data", str(demos), "--seeds", "0", "--out", str(out), "--method", "bc"]
    assert experiment.main(base) == 0
    config = json.loads((out / "config.json").read_text())  # a baseline records its own config, not SPFFO's
    assert config["method"] == "bc" and set(config["config"]) == set(methods.get("bc").config().__dataclass_fields__)
    assert "head_smoothing" not in config["config"] and (out / "checkpoints").is_dir()
    assert json.loads((out / "summary.json").read_text())["option_accuracy"] is None
    assert experiment.main(base) == 2  # a run is there: no silent overwrite
    assert "--resume" in capsys.readouterr().err
    saved = (out / "config.json").read_text()
    # A resume must not change hyper-parameters silently, nor rewrite the saved config.
    assert experiment.main([*base, "--resume", "--baseline-config", '{"learning_rate": 0.01}']) == 2
    assert "config.learning_rate: 0.0003 -> 0.01" in capsys.readouterr().err
    assert (out / "config.json").read_text() == saved
    # It may extend the budget: the baselines resume as SPFFO does, from the loop's checkpoints,
    # after a kill that cut the last line of each log (it is dropped, with a warning).
    for name in ("eval.jsonl", "metrics.jsonl"):
        with open(out / name, "a") as f:
            f.write('{"epoch": 2')
    base[base.index("--max-epochs") + 1] = "30"
    with pytest.warns(UserWarning, match="dropped its last line"):
        assert experiment.main([*base, "--resume"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["max_epochs"] == 30 and config["resumes"][0]["max_epochs"] == [20, 30]
    rows = [json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [10, 20, 30]
    s = json.loads((out / "summary.json").read_text())
    assert s["resumed_from_epoch"] == 20 and s["epochs_run"] == 30


@pytest.mark.parametrize("method,name", [
    # BC is in the fast suite through the resume test below (same pipeline, same config checks).
    pytest.param("bc", "BC", marks=pytest.mark.slow), pytest.param("pffo", "PFFO K=2", marks=pytest.mark.slow),
    pytest.param("iswbc", "ISW-BC", marks=pytest.mark.slow),
    pytest.param("spffo_plain", "SPFFO (plain EM) K=2", marks=pytest.mark.slow),
    pytest.param("hips", "HIPS", marks=pytest.mark.slow), pytest.param("dvl", "DVL", marks=pytest.mark.slow)])
def test_baselines_run_through_the_same_pipeline(demos, tmp_path, method, name):
    out = tmp_path / method
    assert experiment.main(COMMON + ["--method", method, "--options", "2", "--data", str(demos), "--seeds", "0", "1",
                                     "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == name and s["method_key"] == method and len(s["return_deterministic"]["per_seed"]) == 2
    m = methods.get(method)
    assert (s["option_accuracy"] is None) == (method in ("bc", "iswbc", "dvl"))  # HIPS's segment codes are scored
    assert ("return_stochastic" in s) == ("stochastic" in m.variants)
    assert [json.loads(x)["epoch"] for x in (out / "eval.jsonl").read_text().splitlines()] == [10, 20]
    config = json.loads((out / "config.json").read_text())
    # Each run records its own method's config: no SPFFO fields in a baseline's.
    assert config["method"] == method and set(config["config"]) == {f for f in m.config().__dataclass_fields__}
    if method != "spffo_plain":
        assert "head_smoothing" not in config["config"] and "task_constraints" not in config["config"]
    else:  # the ablation: no Lagrangian constraints at all
        assert config["config"]["task_constraints"] == [] and config["config"]["min_usage"] is None
    assert (out / "checkpoints").is_dir()  # baselines checkpoint as SPFFO does


@pytest.mark.slow
def test_option_gail_runs_online_through_the_same_pipeline(demos, tmp_path):
    # Online: --max-epochs counts training iterations in the env; a tiny sampler keeps it cheap.
    out = tmp_path / "og"
    assert experiment.main(["--task", TASK, "--method", "option_gail", "--options", "2", "--data", str(demos),
                            "--max-epochs", "2", "--eval-every", "1", "--eval-every-epochs", "1", "--eval-episodes", "2",
                            "--episode-length", "15", "--seeds", "0", "--out", str(out), "--no-progress",
                            "--baseline-config",
                            '{"num_envs": 2, "rollout_length": 8, "batch_size": 8, "pretrain_epochs": 2}']) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "Option-GAIL K=2" and s["epochs_run"] == 2
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["num_envs"] == 2 and cfg["rollout_length"] == 8 and cfg["num_options"] == 2
    assert 0 <= s["option_accuracy"]["mean"] <= 1 and np.isfinite(s["return_stochastic"]["mean"])
    assert [json.loads(x)["epoch"] for x in (out / "eval.jsonl").read_text().splitlines()] == [1, 2]


def test_method_names_and_run_directories():
    spffo = methods.get("spffo")
    assert spffo.name(4) == "SPFFO" and spffo.name(8) == "SPFFO K=8" and spffo.run_dir(8) == "spffo-k8"
    assert methods.get("bc").name(8) == "BC" and methods.get("bc").run_dir(8) == "bc"  # BC has no options
    assert methods.by_label("PFFO K=2").key == "pffo" and methods.by_label("nothing") is None


def test_the_final_evaluation_uses_the_fitted_normaliser(run, demos, tmp_path):
    """The evaluator takes the normaliser as an input; the spec's (used between chunks) is the
    one the fit computed (model.msgpack of the run holds the fitted one)."""
    from flax import serialization

    from spffo_jax.evaluation import rollouts

    ds = D.Demonstrations.load(demos)
    blob = serialization.msgpack_restore((run / "model.msgpack").read_bytes())
    m = methods.get("spffo")
    config = json.loads((run / "config.json").read_text())["config"]
    cfg = m.config(num_options=config["num_options"], max_epochs=config["max_epochs"])
    spec = m.spec(ds, cfg)
    for name, value in zip(spec.normalizer._fields, spec.normalizer):
        np.testing.assert_allclose(np.asarray(value), np.asarray(blob["normalizer"][name]), rtol=1e-6)
    params = jax.tree.map(jnp.asarray, blob["params"])
    # The run's own evaluator, shapes included: its compiled program comes from the persistent cache.
    run_eval = rollouts.make_evaluator(envs.make(TASK), m, spec, ds, episodes=2, horizon=15, seed=12345,
                                         trajectories=True)
    same = run_eval(params, spec.normalizer)["deterministic"].act
    shifted = run_eval(params, spec.normalizer._replace(mean=spec.normalizer.mean + 3.0))["deterministic"].act
    assert not np.allclose(np.asarray(same), np.asarray(shifted))  # the normaliser given is the one used


def test_the_variants_stepped_in_one_batch_act_as_each_alone(run, demos):
    """SPFFO's three variants share one scan (a switch over the variant index); each must see
    exactly the rollout it gets on its own."""
    from flax import serialization

    from spffo_jax.evaluation import rollouts

    ds = D.Demonstrations.load(demos)
    m = methods.get("spffo")
    config = json.loads((run / "config.json").read_text())["config"]
    spec = m.spec(ds, m.config(num_options=config["num_options"], max_epochs=config["max_epochs"]))
    blob = serialization.msgpack_restore((run / "model.msgpack").read_bytes())
    params = jax.tree.map(jnp.asarray, blob["params"])
    env = envs.make(TASK)
    assert rollouts._same_start([init for init, _ in m.policies(spec).values()])
    out = rollouts.make_evaluator(env, m, spec, ds, episodes=2, horizon=15, seed=12345, trajectories=True)(
        params, spec.normalizer)
    low, high = rollouts.action_range(ds)
    for name, (init, policy) in m.policies(spec).items():
        alone = envs.rollout(env, rollouts.clipped(policy, low, high), jax.tree.map(lambda x: x[1], params),
                             jax.random.PRNGKey(12345), 2, 15, init_carry=init, return_trajectory=True)
        np.testing.assert_allclose(np.asarray(out[name].act[1]), np.asarray(alone.act), atol=1e-5, err_msg=name)
        np.testing.assert_allclose(np.asarray(out[name].returns[1]), np.asarray(alone.returns), rtol=1e-5)
    # The variants differ (else the test could not tell them apart)...
    assert not np.allclose(np.asarray(out["deterministic"].act), np.asarray(out["stochastic"].act))
    # ...and carries that start apart are not batched.
    assert not rollouts._same_start([lambda: jnp.zeros(2), lambda: jnp.ones(2)])
    assert not rollouts._same_start([lambda: jnp.zeros(2), lambda: jnp.zeros(3)])


@pytest.mark.slow
def test_the_biped_pipeline_with_constraints_and_gait_report(tmp_path):
    from experiments import make_demos

    root = tmp_path / "demos"
    root.mkdir()
    traj = make_demos.biped_trajectories(4, 30, seed=0, markov=False)
    D.Demonstrations.create(traj["obs"], traj["act"], traj["mask"], traj["mode"].astype(np.int8), traj["reward"],
                            {"task": "biped"}).save(root / "biped.npz")
    (root / "biped.json").write_text(json.dumps({"demos": {"expert_return_mean": 30.0}, "random_return_mean": -100.0}))
    out = tmp_path / "r"
    assert experiment.main(["--task", "biped", "--data", str(root / "biped.npz"), "--max-epochs", "20",
                            "--eval-every", "10", "--eval-every-epochs", "10", "--eval-episodes", "2",
                            "--episode-length", "20", "--seeds", "0", "1", "--out", str(out), "--no-progress",
                            "--gait-episodes", "3", "--restarts", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    gait = s["gait"]  # the biped's gait report: per seed, 3 episodes of the evaluation horizon
    assert gait["episodes_per_seed"] == 3 and gait["seconds"] == pytest.approx(20 * 0.02)
    for key in ("fall_free_fraction", "table1_within_fraction"):
        assert len(gait[key]["per_seed"]) == 2 and all(0 <= v <= 1 for v in gait[key]["per_seed"])
    assert all(0 < v <= 20 for v in gait["mean_steps_alive"]["per_seed"]) and np.isfinite(gait["expert_speed"])
    assert (out / "fig4_biped_walk.png").stat().st_size > 0 and (out / "biped_walk.gif").read_bytes()[:3] == b"GIF"
    assert s["gait_marginal"]["variant"] == "marginal" and (out / "fig4_biped_walk_marginal.png").stat().st_size > 0
    assert s["fidelity"]["per_seed"][0]["phase_steps"]["demos"]["count"] > 0
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["task_constraints"] == ["torque", "foot_box", "contact"]
    assert config["config"]["head_smoothing"] == experiment.BIPED_HEAD_SMOOTHING == 0.5  # the biped's default
    assert config["config"]["train_window"] == experiment.BIPED_TRAIN_WINDOW == 100  # likewise
    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {"multiplier/contact", "violation/torque"} <= set(metrics[0])


def test_experiment_reads_hdf5_and_minari_demos(demos, tmp_path, monkeypatch):
    """--data takes what `spffo train` takes (datasets.load_any): a D4RL-style HDF5 file (with
    ?mode= naming its hidden-mode field) and a local Minari dataset, not only our .npz."""
    from spffo_jax import cli

    ds = D.Demonstrations.load(demos)

    def resolved(spec):
        args = cli.parse(experiment.Args, COMMON + ["--data", spec, "--out", str(tmp_path / "never")])
        return experiment.resolve(args)

    path = tmp_path / "demos.hdf5"
    ds.to_hdf5(path)
    plan = resolved(f"{path}?mode=mode")
    np.testing.assert_allclose(plan.ds.act[plan.ds.mask], ds.act[ds.mask], rtol=1e-6)
    np.testing.assert_array_equal(plan.ds.mode[plan.ds.mask], ds.mode[ds.mask])
    assert plan.settings["data"] == f"{path}?mode=mode"
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds.to_minari("toy/patrol-v0", author="tests", author_email="tests@example.org", code_permalink="n/a")
    plan = resolved("minari:toy/patrol-v0")
    np.testing.assert_allclose(plan.ds.act[plan.ds.mask], ds.act[ds.mask], rtol=1e-6)
    assert plan.settings["data"] == "minari:toy/patrol-v0"
    assert not (tmp_path / "never").exists()  # resolving writes nothing
