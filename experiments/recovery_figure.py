"""recovery.png, the figure of the recovery benchmark (experiments/bench_recovery.py): every
instance's recovery beside its labelled model's, one panel per family."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def figure(rows: list[dict], path: Path, families_in_order, identifiable: float, cell_key) -> None:
    """The distribution behind the table: one panel per family, one column of dots per cell (K, N,
    T), each dot an instance's recovery by the default fit (filled: identifiable; open: not), with
    the labelled model's recovery of the same instance beside it (grey) and the goal's 0.9."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = [f for f in families_in_order if any(r["family"] == f for r in rows)]
    fig, axes = plt.subplots(1, len(families), figsize=(4.2 * len(families), 3.6), squeeze=False, sharey=True)
    labelled = set()  # each legend entry once

    def once(name):
        if name in labelled:
            return None
        labelled.add(name)
        return name

    for ax, fam in zip(axes[0], families):
        cells = sorted({cell_key(r) for r in rows if r["family"] == fam})
        for x, cell in enumerate(cells):
            g = sorted((r for r in rows if cell_key(r) == cell), key=lambda r: r["instance"])
            dx = np.linspace(-0.12, 0.12, len(g))
            ok = np.array([r["oracle"] >= identifiable for r in g])
            rec = np.array([r["recovery"] for r in g])
            ax.scatter((x + dx)[ok], rec[ok], s=18, color="tab:blue", zorder=3,
                       label=once("default fit (identifiable)") if ok.any() else None)
            ax.scatter((x + dx)[~ok], rec[~ok], s=18, facecolors="none", edgecolors="tab:blue", zorder=3,
                       label=once("default fit (not identifiable)") if (~ok).any() else None)
            lab = [(x + 0.3 + d, r["labelled"]) for d, r in zip(dx, g) if "labelled" in r]
            if lab:
                ax.scatter(*zip(*lab), s=12, marker="s", color="0.6", zorder=2,
                           label=once("labelled model"))
        ax.axhline(0.9, color="tab:red", lw=0.8, ls="--")
        # Past ten cells a panel's three-line labels overlap: one rotated line each instead.
        many = len(cells) > 10
        ax.set_xticks(range(len(cells)), [(f"K={c[1]} N={c[2]} T={c[3]}" if many else f"K={c[1]}\nN={c[2]}\nT={c[3]}")
                                          for c in cells], fontsize=6 if many else 7, rotation=90 if many else 0)
        ax.set_title(fam, fontsize=9)
        ax.set_ylim(min(0.3, min(r["recovery"] for r in rows) - 0.05), 1.03)
    axes[0, 0].set_ylabel("option recovery (held-out)")
    fig.legend(fontsize=7, loc="center left", bbox_to_anchor=(0.06, 0.6))  # the first panel's empty middle
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
