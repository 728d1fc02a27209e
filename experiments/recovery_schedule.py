"""How the instances of `bench_recovery.py` are shared: between the processes of one machine
(a fixed split, or claims under a deadline, longest expected first) and across device calls (each
cell's cost estimated from the rows of earlier ones). Nothing here fits: it decides what to fit."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from spffo_jax.evaluation import summary

# How the processes of one call share a GPU: "mps" (the CUDA Multi-Process Service, kernels side by
# side) or "time-sliced" (the driver's default), as experiments/gpu_recovery.sh found it; "" alone.
SHARING = os.environ.get("SPFFO_GPU_SHARING", "")


def shard_of(todo: list[tuple], done: set, config: tuple, shard: int, num_shards: int) -> list[tuple[int, tuple]]:
    """(1-based grid index, cell) of the instances shard `shard` of `num_shards` runs: every
    `num_shards`-th of those not yet `done` under `config`. The shards split what is left, not
    the whole grid, so on a resumed run no shard idles while another has a queue."""
    left = [(i, cell) for i, cell in enumerate(todo, 1) if (*cell, *config) not in done]
    return left[shard::num_shards]


def estimate(rows: list[dict], cell: tuple, device: str, processes: int, sharing: str = "") -> float:
    """Expected seconds of one instance of cell (K, N, T) on `device`, `processes` sharing it,
    from that device's rows of the same N and T (any family; every GPU's rows where this one has
    none), the nearest K measured, scaled as K**0.75 (the GPU rows give 1.3-1.5 per step of K).
    Rows that timed the whole instance (`elapsed_s`, recorded since 2026-12-22) with the same
    `sharing` give it directly, scaled by processes / theirs, as for one GPU kept busy (with fewer
    processes than theirs an underestimate: the compiles do not shrink). Older rows have only the
    fit's wall time: times 1 + processes / 14, the factor being the call's elapsed time per fit wall
    time measured with 14 processes on one GPU, about 2 (the labelled fit and the compiles come
    on top of the fit), from time-sliced rows where there are any. 0 where nothing of that N and T
    was measured: try it."""
    k, n, t = cell
    same = [r for r in rows if (r["N"], r["T"]) == (n, t) and r["device"] == device] or \
        [r for r in rows if (r["N"], r["T"]) == (n, t) and r["device"] != "cpu" and device != "cpu"]
    if not same:
        return 0.0
    timed = [r for r in same if "elapsed_s" in r and r.get("sharing", "") == sharing]

    def nearest(group):
        k0 = min({r["K"] for r in group}, key=lambda x: (abs(x - k), -x))
        return [r for r in group if r["K"] == k0], (k / k0) ** 0.75

    if timed:
        group, scale = nearest(timed)
        return float(np.mean([r["elapsed_s"] * processes / r["processes"] for r in group])) * scale
    # The factor was measured on time-sliced calls, whose fits run slower than under MPS: their rows
    # first (untagged rows predate MPS), MPS rows only where nothing else is known.
    group, scale = nearest([r for r in same if r.get("sharing", "") != "mps"] or same)
    return float(np.mean([r["wall_s"] for r in group])) * scale * (1 + processes / 14)


def claim_next(order: list[tuple], done: set, config: tuple, claims: Path, seconds_left: float,
               cost: dict) -> tuple | None:
    """The first instance of `order` that is not done under `config`, is expected (`cost`) to
    finish in `seconds_left`, and no other process has claimed: the claim is a file created with
    O_EXCL in `claims`, atomic between the processes of one call. None when nothing fits."""
    for item in order:
        if (*item, *config) in done or cost[item] > seconds_left:
            continue
        try:
            os.close(os.open(claims / "-".join(map(str, item)), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        return item
    return None


def deadline_queue(todo, done, config, rows, opts, num_shards, t0):
    """(1-based grid index, cell) one at a time, longest expected first, until nothing left fits
    before the deadline: the order is fixed once, the claims decide which process runs what.
    What calls finished this way, and where the estimates missed, is in results/README.md."""
    device = summary.provenance()["device"]
    cost = {item: estimate(rows, item[1:4], device, num_shards, SHARING) for item in todo}
    order = sorted(todo, key=lambda item: -cost[item])  # stable: ties keep the grid's order
    claims = Path(opts.claims or Path(opts.out) / "claims")
    claims.mkdir(parents=True, exist_ok=True)
    while (item := claim_next(order, done, config, claims, opts.deadline - (time.time() - t0), cost)) is not None:
        yield todo.index(item) + 1, item
