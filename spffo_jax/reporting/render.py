"""What every report prints of the run store's cells (store.py): mean ± std, the marks of a
cell that is not the spec's size, the row-definition table a report opens with, and the lines
for the rows no cell uses."""

from __future__ import annotations

from typing import Callable

import numpy as np

from spffo_jax.reporting.store import DDOF, Cell, Selection, canonical, differences, fill

STD_NOTE = f"± is the population standard deviation over seeds (ddof {DDOF})"


def describe(settings: dict) -> str:
    """"max_epochs 3000, init random": settings as a row-definition table shows them."""
    return ", ".join(f"{k} {_short(v)}" for k, v in settings.items()) or "the defaults"


def _short(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(map(_short, v)) + "]" if v else "none"
    return "none" if v is None else str(v)


def fmt(stat: dict | None, digits: int = 1, scale: float = 1.0) -> str:
    """"mean ± std" of a stat, "" for None."""
    if stat is None:
        return ""
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def marked(sel: Selection, text: str) -> str:
    """A cell's text with its seeds x episodes where these are not the spec's (like with like:
    a smaller cell is shown, never silently mixed in)."""
    return text if not text or sel.complete else f"{text} ({sel.size})"


def definitions(spec: dict, table_cells: list[Cell], method_label: Callable[[str], str] = str) -> list[str]:
    """The row-definition table a report opens with: row, method, the settings that differ from
    the method's defaults (per column where columns differ), and the seeds x episodes required."""
    lines = ["| row | method | settings that differ from the method's defaults |", "|---|---|---|"]
    for r in spec["rows"]:
        mine = [c for c in table_cells if c.row == r["row"]]
        texts = {}
        for c in mine:
            texts.setdefault(describe(c.overrides), []).append(c.column)
        if len(texts) == 1:
            text = next(iter(texts))
        else:
            text = "; ".join(f"{', '.join(cols)}: {t}" for t, cols in texts.items())
        lines.append(f"| {r['row']} | {method_label(r['method'])} | {text} |")
    need = [] if spec.get("seeds") is None else [f"seeds {span(spec['seeds'])}"]
    if spec.get("episodes") is not None:
        need.append(f"{spec['episodes']} evaluation episodes per seed")
    if need:
        lines += ["", f"Every cell needs {' x '.join(need)}; a cell with other seeds or episodes is shown with its "
                  "own seeds x episodes in parentheses. " + STD_NOTE + "."]
    return lines


def span(seeds) -> str:
    seeds = list(seeds)
    return f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2 else \
        ", ".join(map(str, seeds))


def provenance(rows: list[dict]) -> str:
    """"commit abc1234; cpu; 2026-12-21" of one or more rows (each distinct value once)."""
    def once(name):
        return sorted({str(r.get(name)) if r.get(name) is not None else "not recorded" for r in rows})
    return (f"commit {', '.join(once('commit'))}; {', '.join(once('device'))}; "
            f"{', '.join(sorted({str(r['date'])[:10] for r in rows}))}")


def others(rows: list[dict], table_cells: list[Cell], label: Callable[[dict], str]) -> list[str]:
    """One line per row no cell uses: what it ran, its size and provenance, and why no cell uses
    it: how its settings differ from the nearest cell of its method and task (the cell's value in
    parentheses), its demos, or seeds a later row measured again."""
    lines = []
    for r in rows:
        near = [c for c in table_cells if (c.method, c.task) == (r["method"], r["task"])]
        size = f"{len(r['seeds'])} seeds" + ("" if r.get("episodes") is None else f" x {r['episodes']} episodes")
        ret = np.asarray(r.get("values", {}).get("return") or [], float)
        value = f": return {ret.mean():.1f} ± {ret.std(ddof=DDOF):.1f}" if ret.size else ""
        lines.append(f"- {label(r)}, {size}{value} ({provenance([r])})" + (_why(r, near) if near else ""))
    return lines


def _why(row: dict, near: list[Cell]) -> str:
    filled = canonical(fill(row["settings"], near[0].defaults))
    best = min(near, key=lambda c: (len(differences(filled, c.settings)), c.episodes != row.get("episodes")))
    diff = differences(filled, best.settings)
    parts = [", ".join(f"{k} {_short(v)} ({_short(best.settings.get(k))})" for k, v in diff.items())] if diff else []
    unknown = sorted(f for f, h in row.get("data", {}).items() if h is None)
    if unknown:
        parts.append(f"{', '.join(unknown)} of unknown checksum")
    elif canonical(row.get("data", {})) != best.data:
        parts.append("other demos")
    if parts:
        name = f"{best.table}'s {best.row}" if best.table else best.row
        return f": differs from {name} in {'; '.join(parts)}"
    if row.get("episodes") == best.episodes and set(row["seeds"]) <= set(best.seeds or row["seeds"]):
        return ": its seeds measured again by a later row of the same settings"
    return ": seeds or episodes the table does not count"
