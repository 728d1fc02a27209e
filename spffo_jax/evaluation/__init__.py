"""Evaluation: rollouts of a learned policy in its MJX env (rollouts.py), fidelity to the
demonstrations (fidelity.py), how observable a mode is (observability.py), option recovery
(metrics.py) and summary.json (summary.py)."""
