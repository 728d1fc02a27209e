"""The pipeline: every learner behind one interface (methods.py), one experiment (a fit and its
evaluation; experiment.py) and sweeps of them (sweep.py)."""
