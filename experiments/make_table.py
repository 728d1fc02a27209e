"""Table 2, the biped report and the figures from the runs (the library's `spffo table`).

    .venv/bin/python experiments/make_table.py --runs runs --out results
"""

import sys

from spffo_jax.reporting.tables import main

if __name__ == "__main__":
    sys.exit(main())
