"""experiments/defaults_study.py: the probes' report and its bad input."""

import json

import pytest

from experiments import defaults_study


def _row(**over):
    row = {"task": "patrol", "data_dir": "data/demos", "cfg": {"init": "auto"}, "window": 148, "seeds": [0, 1],
           "episodes": 16, "success": [1.0, 0.5], "option_match": [0.98, None], "chosen_restart": [1, 0],
           "restart_scores": [[0.5, 0.6], [0.7, 0.4]], "fit_s": 10, "commit": "abc1234", "device": "cpu", "date": "d"}
    return {**row, **over}


def test_report_marks_each_seeds_kept_restart_and_names_the_pieces():
    text = defaults_study.report([_row(), _row(window=None, task="cue")])
    patrol = next(x for x in text.splitlines() if x.startswith("| patrol"))
    assert "| 148 | 100, 50 (2 x 16; seeds 0-1) | 0.98,  | 0.5000, 0.6000*; 0.7000*, 0.4000 | cpu, abc1234 |" in patrol
    assert "| whole demos |" in next(x for x in text.splitlines() if x.startswith("| cue"))


@pytest.mark.parametrize("seeds, words", [([3], "(1 x 16; seed 3)"), ([0, 1, 2, 3, 4], "(5 x 16; seeds 0-4)"),
                                          ([1, 4], "(2 x 16; seeds 1, 4)")])
def test_report_names_the_seeds_a_probe_ran(seeds, words):
    row = _row(seeds=seeds, success=[1.0] * len(seeds), option_match=[0.9] * len(seeds),
               chosen_restart=[0] * len(seeds), restart_scores=[[0.5]] * len(seeds))
    assert words in defaults_study.report([row])


@pytest.mark.parametrize("argv", [["--cfg", "{bad json"], ["--cfg", json.dumps({"init": "nope"})],
                                  ["--episodes", "0"], ["--starts", "4", "--decision", "0.6", "0.3"]])
def test_bad_input_is_one_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        defaults_study.main(argv)
    assert e.value.code == 2 and "error:" in capsys.readouterr().err


def test_report_lists_the_starts_match_apart_from_the_fits():
    starts = {"kind": "starts", "task": "patrol", "data_dir": "data/demos/draws/s1", "num_options": 4,
              "start_match": {"linear_hmm": 0.4, "decision_points": 0.657}, "device": "cpu", "commit": "abc1234"}
    text = defaults_study.report([_row(), starts])
    assert sum(x.startswith("| patrol") for x in text.splitlines()) == 2
    # rows from before --decision ran at warm_start's thresholds, and say so
    assert "| patrol | data/demos/draws/s1 | 4 | 0.2, 0.45 | linear_hmm 0.400, decision_points 0.657 | cpu, abc1234 |" in text
    other = {**starts, "decision": [0.3, 0.6]}
    assert "| 4 | 0.3, 0.6 | linear_hmm" in defaults_study.report([other])


def test_five_seed_probes_are_tabled_side_by_side_and_one_seed_probes_are_not():
    five = dict(seeds=[0, 1, 2, 3, 4], success=[1.0, 1.0, 0.0, 0.0, 0.5], option_match=[0.9] * 5,
                chosen_restart=[0] * 5, restart_scores=[[0.5]] * 5, episodes=32, device="gpu")
    rows = [_row(cfg={"min_std": 0.6}, **five), _row(cfg={"min_std": 0.5}, task="cue", **five),
            _row(cfg={"min_std": 0.4})]  # one-seed probe: listed above, not in the side-by-side table
    lines = defaults_study.report(rows).splitlines()
    head = next(i for i, x in enumerate(lines) if x.startswith("| task | demos | `"))
    assert lines[head] == '| task | demos | `{"min_std": 0.6}` | `{"min_std": 0.5}` |'
    assert lines[head + 2:head + 4] == ["| cue | data/demos |  | 50.0 ± 44.7 |",  # population std: ddof 0
                                        "| patrol | data/demos | 50.0 ± 44.7 |  |"]
    assert defaults_study.report([_row()]).count("side by side") == 0


def test_a_five_seed_cell_of_another_commit_or_device_says_so():
    five = dict(seeds=[0, 1, 2, 3, 4], success=[1.0] * 5, option_match=[0.9] * 5, chosen_restart=[0] * 5,
                restart_scores=[[0.5]] * 5, episodes=32, device="gpu")
    text = defaults_study.report([_row(**five), _row(task="cue", **{**five, "commit": "def5678"})])
    assert "| cue | data/demos | 100.0 ± 0.0 (5 x 32, gpu, def5678) |" in text
    assert "| patrol | data/demos | 100.0 ± 0.0 |" in text
