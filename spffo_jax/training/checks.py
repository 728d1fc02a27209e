"""The checks of the training fields every method's Config has, in one place.

SPFFO's Config and the baselines' TrainConfig (and so every baseline) validate these in their
__post_init__, so a bad value fails where the Config is made: on the command line before
anything is written, not in the loop after config.json is.
"""

from __future__ import annotations


def shared(cfg) -> dict[str, bool]:
    """{field: valid} of the shared training fields (those `cfg` has)."""
    vf, tf = cfg.validation_fraction, cfg.test_fraction
    checks = {
        "learning_rate": cfg.learning_rate > 0,
        "batch_size": cfg.batch_size >= 1,
        "max_epochs": cfg.max_epochs >= 1,
        "grad_clip": cfg.grad_clip > 0,
        "eval_every": cfg.eval_every >= 1,
        "restarts": cfg.restarts >= 1,
        "patience": cfg.patience is None or cfg.patience >= 1,
        "hidden_sizes": all(h >= 1 for h in cfg.hidden_sizes),
        "train_window": cfg.train_window is None or (isinstance(cfg.train_window, int) and cfg.train_window >= 1),
        # training/split.py: a validation split, a test split or none, and something left to train on
        "validation_fraction": 0.0 < vf < 1.0 and vf + tf < 1.0,
        "test_fraction": 0.0 <= tf < 1.0 and vf + tf < 1.0,
    }
    if hasattr(cfg, "num_options"):
        checks["num_options"] = cfg.num_options >= 1
    return checks


def require(cfg, checks: dict[str, bool], name: str = "Config") -> None:
    """ValueError naming every field whose check failed, with its value."""
    bad = [field for field, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{name}: invalid {', '.join(f'{b}={getattr(cfg, b)!r}' for b in bad)}")
