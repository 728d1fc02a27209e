"""Baselines of the paper's Table 2, sharing SPFFO's data format and evaluation."""
