"""results/stages_paths_main.png: the staged tasks' paths of four methods, readable at page width.

    python experiments/stages_paths_subset.py [--out results]

`experiments/stages.py --figure` draws every method (results/stages_paths.png, 12 columns); this
draws the four that carry the finding from the same stored first-seed paths (results/stages_paths/):
BC (no memory), SPFFO with its defaults, SPFFO with the decision-point start and the std floor, and
the GRU BC (memory, no options).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run as a script: the repository's packages (envs, experiments)
    sys.path.insert(0, str(REPO_ROOT))

from experiments import stages_report  # noqa: E402

METHODS = ("BC", "SPFFO", "SPFFO (decision-point start, std floor)", "BC with memory (GRU, reference)")
TASKS = ("patrol", "cue", "patrol_signal")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO_ROOT / "results")
    args = p.parse_args(argv)
    paths = stages_report.load_paths(args.out, TASKS, list(METHODS))
    missing = [f"{m} on {t}" for t in TASKS for m in METHODS if (m, t) not in paths]
    if missing:
        print(f"no stored paths for {', '.join(missing)} under {args.out / 'stages_paths'}", file=sys.stderr)
        return 2
    path = args.out / "stages_paths_main.png"
    stages_report.figure(path, paths, list(TASKS), list(METHODS))
    # A palette of 64 colours keeps the lines and text and a quarter of the bytes (the repository
    # stays under its 20 MB budget).
    from PIL import Image

    Image.open(path).convert("RGB").quantize(colors=64).save(path, optimize=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
