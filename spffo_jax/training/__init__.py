"""Training: the host loop every learner shares (loop.py), its orbax checkpoints (checkpoint.py),
a fit's result (result.py), TensorBoard logging (tensorboard.py) and the `spffo train` command
(train.py)."""
