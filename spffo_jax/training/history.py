"""What the host loop (loop.py) logs and reads back: one metrics.jsonl row per epoch and member,
the history of every scalar metric, and the summary of a chunk's last epoch that the progress
bar and callbacks see. A resume keeps the rows its checkpoint covers (jsonl.keep).
"""

from __future__ import annotations

import jax
import numpy as np

from spffo_jax.training import jsonl


def summary(rows: list[dict]) -> dict:
    """Every metric of one epoch's member rows, averaged over the members that have it finite;
    a vector metric (option usage, a multiplier per option) becomes one entry per index."""
    out = {}
    for name in rows[0]:
        if name in ("epoch", "seed", "restart"):
            continue
        values = [r.get(name) for r in rows]
        if all(isinstance(v, list) for v in values):
            flat = np.asarray(values, float).reshape(len(rows), -1)
            finite = np.isfinite(flat)
            sums, counts = np.where(finite, flat, 0.0).sum(0), finite.sum(0)
            out.update({f"{name}/{i}": float(sums[i] / counts[i]) if counts[i] else float("nan")
                        for i in range(flat.shape[1])})
            continue
        vals = [v for v in values if isinstance(v, float) and np.isfinite(v)]
        if vals or all(isinstance(v, float) for v in values):
            out[name] = float(np.mean(vals)) if vals else float("nan")
    return out


def metric_rows(metrics: dict, scores, first_epoch: int, seeds, restarts: int) -> list[dict]:
    """One JSON row per (epoch, member). Vector metrics (usage, multipliers) become lists."""
    metrics = jax.device_get(metrics)
    scores = np.asarray(scores)
    num_epochs = next(iter(metrics.values())).shape[1] if metrics else 1
    rows = []
    for e in range(num_epochs):
        for m in range(len(seeds) * restarts):
            row = {"epoch": first_epoch + e + 1, "seed": seeds[m // restarts], "restart": m % restarts}
            for name, value in metrics.items():
                v = np.asarray(value[m, e])
                row[name] = v.tolist() if v.ndim else float(v)
            # Selection scores are measured at the end of each chunk only.
            row["selection_score"] = float(scores[m]) if e == num_epochs - 1 else None
            rows.append(row)
    return rows


def append(history: dict, rows: list[dict]) -> None:
    for row in rows:
        for name, value in row.items():
            if name in ("epoch", "seed", "restart") or isinstance(value, list):
                continue
            history.setdefault(name, []).append(np.nan if value is None else value)


def read(path: str, upto_epoch: int, seeds, restarts: int) -> dict:
    """Keep the rows of epochs a checkpoint covers; drop those a killed run wrote after it."""
    history: dict[str, list] = {}
    rows = jsonl.keep(path, lambda r: r["epoch"] <= upto_epoch and r["seed"] in seeds and r.get("restart", 0) < restarts)
    append(history, rows)
    return history
