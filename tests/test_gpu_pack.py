"""experiments/gpu_share.sh's gpu_pack_runs: what a device call returns of its runs. The tool
returns at most 8 files of 16 MiB, so a cut run comes back alone, with its latest checkpoint."""
import subprocess
import tarfile
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "gpu_share.sh"


def _write(path: Path, text: str = "x") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


@pytest.fixture
def packed(tmp_path):
    cut = tmp_path / "runs/ant/spffo/sweep-5seeds"
    for name in ("config.json", "metrics.jsonl"):
        _write(cut / name)
    for step in ("10", "20", "20.orbax-checkpoint-tmp-3"):  # orbax writes a step under a tmp name first
        _write(cut / "checkpoints" / step / "state")
    done = tmp_path / "runs/ant/bc/sweep-5seeds"
    for name in ("config.json", "summary.json"):
        _write(done / name)
    _write(tmp_path / "out/logs/ant_spffo_k4.log", "log")
    subprocess.run(["bash", "-c", f". {SCRIPT}; gpu_pack_runs out"], cwd=tmp_path, check=True)
    return tmp_path / "out"


def _names(path: Path) -> set:
    with tarfile.open(path) as tar:
        return {m.name for m in tar.getmembers() if m.isfile()}


def test_a_cut_run_returns_alone_with_its_latest_complete_checkpoint(packed):
    assert sorted(p.name for p in packed.iterdir()) == ["resume-ant-spffo-sweep-5seeds.tar.gz", "rows.tar.gz",
                                                        "runs.tar.gz"]
    run = "runs/ant/spffo/sweep-5seeds"
    assert _names(packed / "resume-ant-spffo-sweep-5seeds.tar.gz") == {
        f"{run}/config.json", f"{run}/metrics.jsonl", f"{run}/checkpoints/20/state"}


def test_the_logs_come_back_inside_the_rows_not_as_files_of_their_own(packed):
    names = _names(packed / "rows.tar.gz")
    assert any(n.endswith("logs/ant_spffo_k4.log") for n in names)
    assert {"runs/ant/bc/sweep-5seeds/summary.json", "runs/ant/spffo/sweep-5seeds/config.json"} <= names
    assert not (packed / "logs").exists()
