"""Tables and figures from the runs: cells.py (what a run contributes), tables.py, figures.py."""
