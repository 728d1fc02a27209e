"""`spffo sweep`: it imports, shows its help, and plans the runs it would make."""

import subprocess
import sys
from pathlib import Path

from spffo_jax import cli

REPO = Path(__file__).resolve().parents[1]


def test_sweep_imports_and_shows_its_help():
    out = subprocess.run([sys.executable, "-m", "spffo_jax.cli", "sweep", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    assert "--methods" in text and "[default: spffo]" in text and "--dry-run" in text


def test_sweep_dry_run_plans_one_run_per_method_and_makes_none(tmp_path, capsys):
    runs = tmp_path / "runs"
    code = cli.main(["sweep", "--task", "cue", "--methods", "spffo,bc", "--seeds", "2", "--runs", str(runs),
                     "--data-dir", str(tmp_path), "--dry-run"])
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and all("(dry run)" in line for line in lines)
    assert str(runs / "cue" / "spffo" / "sweep-2seeds") in lines[0]
    assert str(runs / "cue" / "bc" / "sweep-2seeds") in lines[1]
    assert not runs.exists()
