"""Optional TensorBoard logging beside metrics.jsonl (`--tensorboard`; `tensorboard --logdir runs/`).

The host loop hands its chunk summary (every scalar metric of the chunk's last epoch, averaged
over seeds and restarts: loss, Q, likelihoods, multipliers, violations, option usage, and the
last evaluation's return) to `Writer.scalars`; names with a '/' keep it as TensorBoard's group
(`multiplier/option_usage`, `violation/...`).
"""

from __future__ import annotations

import math
from pathlib import Path


class Writer:
    def __init__(self, logdir: str | Path):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise SystemExit("--tensorboard needs tensorboardX: pip install tensorboardX") from None
        self._writer = SummaryWriter(str(logdir))

    def scalars(self, epoch: int, values: dict) -> None:
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._writer.add_scalar(name if "/" in name else f"train/{name}", value, epoch)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
