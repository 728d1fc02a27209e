"""experiments/gpu_stages.sh: one process per TASK:ROW[:SEEDS[:DATA]] spec, whose rows come back in one
file. Run here with a stand-in for experiments/stages.py that records how it was called."""
import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
STUB = """import json, os, sys
from pathlib import Path
a = sys.argv[1:]
if os.environ.get("STUB_FITS"):  # a fit's checkpoint and feature cache, as stages.py --checkpoints writes them
    fit = Path(a[a.index("--checkpoints") + 1]) / a[a.index("--tasks") + 1] / "row" / "s0-key"
    fit.mkdir(parents=True, exist_ok=True)
    for step in ("90", "100"):
        (fit / "checkpoints" / step).mkdir(parents=True, exist_ok=True); (fit / "checkpoints" / step / "state").write_text(step)
    (fit / "features-x.msgpack").write_text("cache"); (fit / "metrics.jsonl").write_text("{}")
    big = fit.parent.parent / "BC_RNN_LSTM_2x400_GMM_5_reference" / "s0-key"  # tens of MB: stays on the machine
    big.mkdir(parents=True, exist_ok=True); (big / "carry.msgpack").write_text("state")
out = Path(a[a.index("--out") + 1]); out.mkdir(parents=True, exist_ok=True)
rest = a[a.index("--seeds") + 1:] if "--seeds" in a else None
seeds = None if rest is None else rest[:next(i for i, x in enumerate(rest) if x.startswith("--"))]
data = a[a.index("--data") + 1] if "--data" in a else None
row = {"task": a[a.index("--tasks") + 1], "method": a[a.index("--methods") + 1], "seeds": seeds, "data": data, "argv": a}
(out / "stages_runs.jsonl").open("a").write(json.dumps(row) + "\\n")
print("success 100 %")
"""


def _run_with_stub(tmp_path, env: dict, *specs) -> Path:
    """gpu_stages.sh in a copy of experiments/ whose stages.py is STUB; returns its OUT."""
    (tmp_path / "experiments").mkdir()
    for name in ("gpu_stages.sh", "gpu_share.sh"):
        shutil.copy(EXPERIMENTS / name, tmp_path / "experiments" / name)
    (tmp_path / "experiments" / "stages.py").write_text(STUB)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").symlink_to(sys.executable)
    subprocess.run(["bash", "experiments/gpu_stages.sh", "out", "60", *specs], cwd=tmp_path,
                   env={"PATH": f"{bin_dir}:/usr/bin:/bin", "MPS": "0", **env}, check=True, capture_output=True)
    return tmp_path / "out"


def test_each_spec_is_one_process_and_the_rows_come_back_in_one_file(tmp_path):
    out = _run_with_stub(tmp_path, {"STAGES_ARGS": "--episodes 4"}, "patrol:SPFFO (library defaults):0,1",
                         "cue:BC", "cue:BC:3:data/demos/draws/s1")
    assert [p.name for p in out.iterdir()] == ["stages.tar.gz"]  # one of the 8 files a call returns
    with tarfile.open(out / "stages.tar.gz") as tar:
        rows = [json.loads(line) for line in tar.extractfile("stages/stages_runs.jsonl").read().splitlines()]
        logs = [m.name for m in tar.getmembers() if m.name.startswith("stages/logs/")]
    rows.sort(key=lambda r: (r["task"], r["seeds"] or []))
    assert [(r["task"], r["method"], r["seeds"], r["data"]) for r in rows] == [
        ("cue", "BC", None, None), ("cue", "BC", ["3"], "data/demos/draws/s1"),  # no seeds: stages.py's own
        ("patrol", "SPFFO (library defaults)", ["0", "1"], None)]  # no DATA: stages.py's data/demos
    assert all(r["argv"][-4:-2] == ["--episodes", "4"] for r in rows)
    assert len(logs) == 3


def test_the_fits_latest_checkpoints_come_back_for_the_next_call_and_nothing_else(tmp_path):
    out = _run_with_stub(tmp_path, {"STUB_FITS": "1"}, "patrol:PFFO:0", "cue:BC")
    assert sorted(p.name for p in out.iterdir()) == ["stages.tar.gz", "stages_checkpoints.tar.gz"]
    with tarfile.open(out / "stages_checkpoints.tar.gz") as tar:
        files = sorted(m.name for m in tar.getmembers() if m.isfile())
    # unpacked at the repository root, it is the folder the next call carries and resumes from
    assert files == ["runs/stages_checkpoints/cue/row/s0-key/checkpoints/100/state",
                     "runs/stages_checkpoints/patrol/row/s0-key/checkpoints/100/state"]


def test_no_spec_is_an_error(tmp_path):
    r = subprocess.run(["bash", str(EXPERIMENTS / "gpu_stages.sh"), str(tmp_path / "out"), "60"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no TASK:ROW" in r.stderr


def test_a_spec_s_fifth_field_is_flags_for_that_process_alone(tmp_path):
    out = _run_with_stub(tmp_path, {}, "patrol:BC-RNN:0:data/demos/draws/s1:--bc-rnn-pretune episode",
                         "patrol:BC-RNN:0:data/demos/draws/s1")
    with tarfile.open(out / "stages.tar.gz") as tar:
        rows = [json.loads(line) for line in tar.extractfile("stages/stages_runs.jsonl").read().splitlines()]
    flagged = sorted("--bc-rnn-pretune" in r["argv"] for r in rows)
    assert flagged == [False, True]
    assert all(r["seeds"] == ["0"] and r["data"] == "data/demos/draws/s1" for r in rows)
    assert [r["argv"][r["argv"].index("--bc-rnn-pretune") + 1] for r in rows if "--bc-rnn-pretune" in r["argv"]] == \
        ["episode"]
