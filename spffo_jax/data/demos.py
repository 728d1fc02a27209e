"""`spffo demos`: regenerate the demonstration datasets from the experts (experiments/make_demos.py).

The generator lives with the other experiment scripts of the source checkout; this command
runs it, so it needs that checkout (an installed wheel has no experts to run).
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "make_demos.py"


def main(argv=None) -> int:
    if not SCRIPT.exists():
        print(f"error: spffo demos needs the source checkout ({SCRIPT} is missing)", file=sys.stderr)
        return 2
    module = runpy.run_path(str(SCRIPT), run_name="spffo_demos")
    return int(module["main"](list(sys.argv[1:] if argv is None else argv)) or 0)


if __name__ == "__main__":
    sys.exit(main())
