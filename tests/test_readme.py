"""README.md: short, its generated blocks up to date, every number in them in the file it cites,
and its library example runs."""

import re
from pathlib import Path

from experiments import readme_table

ROOT = Path(__file__).resolve().parents[1]

README = (ROOT / "README.md").read_text()
NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?![\w.]*\.(?:md|json|jsonl|png)\b)")


def _block(name: str) -> str:
    begin, end = readme_table.BLOCKS[name]
    return README.split(begin)[1].split(end)[0]


def test_readme_is_at_most_1200_words():
    assert len(README.split()) <= 1200  # what `wc -w README.md` counts


def test_the_two_commands_come_first():
    first = README.split("```")[1]
    assert "make install train" in first and "make test" in first


def test_generated_blocks_are_up_to_date():
    assert readme_table.update(README, readme_table.render()) == README, "run `make readme-table`"


def _rows():
    for line in _block("results").splitlines():
        if line.startswith("| ") and not line.startswith("| measured"):
            *text, files = [c.strip() for c in line.strip().strip("|").split("|")]
            yield " ".join(text), files


def test_results_table_is_short():
    rows = list(_rows())
    assert 1 <= len(rows) <= 12
    for text, files in rows:
        assert len(f"{text} {files}".split()) <= 40, text


def _in_file(x: str, values: list) -> bool:
    """`x` as printed (its decimals) is one of the file's numbers, or a fraction of one as a percent."""
    decimals = len(x.split(".")[1]) if "." in x else 0
    tol = 0.5 * 10 ** -decimals + 1e-9
    return any(abs(v - float(x)) <= tol or abs(100 * v - float(x)) <= tol for v in values)


def _numbers_of(files: str) -> list:
    paths = re.findall(r"`([^`]+)`", files)
    assert paths, f"a row cites no file: {files}"
    text = ""
    for p in paths:
        assert (ROOT / p).is_file(), p
        text += (ROOT / p).read_text()
    return [float(v) for v in NUMBER.findall(text)]


def _strip_code(text: str) -> str:
    return re.sub(r"`[^`]*`", "", text)


def test_every_number_in_the_results_table_is_in_the_file_it_cites():
    for text, files in _rows():
        values = _numbers_of(files)
        for x in NUMBER.findall(_strip_code(text)):
            assert _in_file(x, values), f"{x} ({text!r}) is not in {files}"


def test_every_number_in_the_speed_lines_is_in_the_file_they_cite():
    lines = [line for line in _block("speed").splitlines() if line.startswith("- ")]
    assert lines
    cited = None
    for line in lines:
        files = " ".join(f"`{p}`" for p in re.findall(r"`(results/[^`]+)`", line))
        cited = files or cited  # a line that cites none reads the file of the line before
        values = _numbers_of(cited)
        for x in NUMBER.findall(_strip_code(line)):
            assert _in_file(x, values), f"{x} ({line!r}) is not in {cited}"


def test_a_number_not_in_its_file_is_caught():
    (text, files), *_ = _rows()
    assert not _in_file("1234.5", _numbers_of(files))


def test_stale_block_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    stale = README.replace("| measured | result |", "| measured |  result |", 1)  # the block's header row
    assert stale != README
    readme.write_text(stale)
    assert readme_table.main(["--readme", str(readme), "--check"]) == 1
    assert readme_table.main(["--readme", str(readme)]) == 0
    assert readme.read_text() == README


def test_library_example_runs(tmp_path, monkeypatch):
    """The README's library example, on a small problem: what it shows a user works."""
    (code,) = [b for b in re.findall(r"```python\n(.*?)```", README, flags=re.S) if "spffo.fit" in b]
    monkeypatch.chdir(tmp_path)
    from spffo_jax.data import synthetic
    from spffo_jax.training import train

    # The example reads a run that the CLI lines above it wrote to runs/mine.
    synthetic.switching_linear(num_trajectories=12, horizon=20, num_modes=2, seed=0).save("demos.npz")
    assert train.main(["--data", "demos.npz", "--out", "runs/mine", "--seeds", "0", "--options", "2", "--hidden", "8",
                       "--max-epochs", "5", "--restarts", "1", "--no-progress"]) == 0
    small = re.sub(r"num_trajectories=\d+", "num_trajectories=12", code)
    small = re.sub(r"max_epochs=\d+", "max_epochs=5", small)
    small = re.sub(r"horizon=\d+", "horizon=20", small)
    assert small != code
    exec(compile(small, "README.md", "exec"), {})
