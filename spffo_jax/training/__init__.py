"""Training: the host loop every learner shares (loop.py), its orbax checkpoints (checkpoint.py)
and JSON-lines logs (jsonl.py), the train/validation/test splits (split.py), a fit's result
(result.py), TensorBoard logging (tensorboard.py) and the `spffo train` command (train.py)."""
