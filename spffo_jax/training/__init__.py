"""Training: the host loop every learner shares (loop.py), what it logs and reads back
(history.py, jsonl.py), its orbax checkpoints (checkpoint.py), the train/validation/test splits
(split.py), the checks of the training fields every Config has (checks.py), a fit's result
(result.py), TensorBoard logging (tensorboard.py) and the `spffo train` command (train.py)."""
