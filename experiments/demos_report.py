"""The datasets' cards (checksums per backend, observability checks) and results/demos.md, for
experiments/make_demos.py."""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import jax
import numpy as np

from spffo_jax import data as D
from spffo_jax.evaluation.observability import mode_observability


def backend() -> str:
    """The machine kind a checksum belongs to: MJX on CPU and GPU need not agree bit for bit."""
    return "gpu" if jax.default_backend() in ("gpu", "cuda", "rocm") else jax.default_backend()


def record_checksum(entry: dict, path: Path, previous: dict | None) -> None:
    """entry["checksum"] = the sha256 of the file just written (``data.checksums``: what the run
    store keys a result's demos by, so a Table 2 cell names the dataset this card describes), and
    entry["regenerated"][backend] = the same, beside the other backends' regenerations kept from
    the previous card of the same settings. MJX on another backend, and on another CPU model or
    JAX release, need not agree bit for bit (the shipped patrol demos of 2026-12-20 differ from a
    regeneration of 2026-12-24 in 13 float16 values, the chaotic biped's everywhere), so a
    regeneration is checked against its own backend's entry; a change there is said loudly."""
    regenerated = dict((previous or {}).get("regenerated", {}))
    mine = D.checksums(path)[Path(path).name]
    old = regenerated.get(backend(), {}).get("checksum")
    if old is not None and old != mine:
        print(f"  warning: {Path(path).name} regenerated on {backend()} with checksum {mine[:16]}, the card had "
              f"{old[:16]}: the expert, the settings, the software or the machine changed", flush=True)
    regenerated[backend()] = {"checksum": mine, "jax": jax.__version__, "date": datetime.date.today().isoformat()}
    entry["checksum"], entry["regenerated"] = mine, regenerated


def _same_settings(previous: dict | None, card: dict) -> dict | None:
    keys = ("generator_version", "seed", "N", "T", "dart_noise")
    if previous and all(previous.get(k) == card.get(k) for k in keys):
        return previous
    return None


def bc_check(ds: D.Demonstrations, epochs: int, seed: int) -> dict:
    """Held-out action log-likelihood per step: Markov BC vs the same BC given the mode."""
    from spffo_jax import spffo

    cfg = spffo.Config(num_options=1, max_epochs=epochs, patience=max(epochs // 5, 10), min_usage=None,
                       seed=seed, eval_every=10)
    markov = spffo.fit(ds, cfg, progress=False)
    onehot = np.eye(int(ds.mode.max()) + 1, dtype=np.float32)[ds.mode]
    with_mode = D.Demonstrations.create(np.concatenate([ds.obs.astype(np.float32), onehot], -1), ds.act,
                                        ds.mask, ds.mode, ds.reward, ds.meta)
    given = spffo.fit(with_mode, cfg, progress=False)
    return {"markov_bc_heldout_loglik": float(markov.heldout_ll[0]),
            "bc_with_mode_heldout_loglik": float(given.heldout_ll[0]),
            "gap_per_step": float(given.heldout_ll[0] - markov.heldout_ll[0]),
            "epochs": epochs, "held_out_trajectories": int(len(markov.validation_indices))}


def complete(out: Path, task: str, files) -> bool:
    """Whether `out` has all of a task's dataset `files` and a card not marked incomplete (a call
    cut by its time limit leaves the card of the phases it finished, marked)."""
    card = out / f"{task}.json"
    return (all((out / f).exists() for f in files) and card.exists()
            and "incomplete" not in json.loads(card.read_text()))


def kept_phases(previous: dict | None, out: Path, phases) -> list[str]:
    """The phases that --missing need not redo: a dataset whose file is in `out` with the checksum
    its card (of the same settings) names, and the random return once the card has it. A carried
    or shipped dataset is never overwritten by a regeneration that would differ from it (MJX on
    another machine does not reproduce it bit for bit), only the missing files are made."""
    if not previous:
        return []
    kept = []
    for phase in phases:
        entry = previous.get(phase)
        if phase == "random":
            if previous.get("random_return_mean") is not None:
                kept.append(phase)
        elif entry and entry.get("checksum") and (out / entry["file"]).exists() \
                and D.checksums(out / entry["file"])[entry["file"]] == entry["checksum"]:
            kept.append(phase)
    return kept


def _print_observability(task: str, obs: dict) -> None:
    print(f"  {task}: mode from the current obs, held-out accuracy {obs['accuracy']:.3f} vs majority "
          f"{obs['majority']:.3f}", flush=True)


def update_cards(demos_dir: Path, tasks=None, seed: int = 0) -> list[str]:
    """Add (or refresh) ``mode_observability`` in the cards of demos_dir from their saved .npz,
    without regenerating anything: the demos' check at the card's top level, the Markov
    control's inside ``markov_control``. Only those fields change. Returns the tasks updated."""
    done = []
    for card_path in sorted(Path(demos_dir).glob("*.json")):
        card = json.loads(card_path.read_text())
        if tasks and card["task"] not in tasks:
            continue
        for key in ("demos", "markov_control"):
            ds = D.Demonstrations.load(Path(demos_dir) / card[key]["file"])
            obs = mode_observability(ds, seed=int(card.get("seed", seed)))
            if key == "demos":
                card["mode_observability"] = obs
                _print_observability(card["task"], obs)
            else:
                card[key]["mode_observability"] = obs
        card_path.write_text(json.dumps(card, indent=2) + "\n")
        done.append(card["task"])
    return done


def write_summary(demos_dir: Path, path: Path) -> None:
    """results/demos.md: one row per dataset card in demos_dir. Notes written below the
    table by hand (anything after its last row) are kept."""
    notes = []
    if path.exists():
        old = path.read_text().splitlines()
        rows = [i for i, line in enumerate(old) if line.startswith("|")]
        notes = old[rows[-1] + 1:] if rows else []
    lines = ["# Demonstration datasets (data/demos)", "",
             "Written by `experiments/make_demos.py` from the cards `data/demos/<task>.json`. Returns use the "
             "task's own reward over the recorded steps (1000 unless the demonstrator fell; the staged tasks "
             "have their own horizons and sparse rewards, and their expert success is in `results/stages.md`). "
             "Hidden-variable check: held-out action log-likelihood per step of a Markov BC (SPFFO with K=1) on "
             "the non-Markov demos, against the same BC given the hidden mode as a one-hot; a positive gap means "
             "the hidden variable carries information about the action that the state does not. Mode from obs: "
             "held-out accuracy of an MLP classifier predicting the hidden mode from the current observation "
             "alone (`spffo_jax/evaluation/observability.py`: 80/20 split by trajectory), against the majority-class rate; "
             "near 1, a flat policy already knows the mode.", "",
             "Expert bars: whether the expert passed its bars (`experiments/expert_bars.py`, on its card) when "
             "the demos were made. Shipped: the .npz files are in the repository; the others are made by "
             "`make demos TASKS=<task>` on the machine that needs them. Checksum: the demos file's sha256 (first 12 "
             "digits), what Table 2's cells name their data by; the card also keeps each backend's regeneration "
             "(cpu, gpu), which need not agree bit for bit. Returns are mean ± std over trajectories "
             "(population std, ddof 0).", "",
             "| task | mechanism | N x T | expert return (demos) | expert return (Markov control) | random return "
             "| Markov BC | BC + mode | gap | mode from obs | majority | MB | expert bars | shipped | checksum |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for card_path in sorted(demos_dir.glob("*.json")):
        c = json.loads(card_path.read_text())
        d, m, h = c["demos"], c["markov_control"], c.get("hidden_variable_check", {})
        o = c.get("mode_observability", {})
        fmt = lambda k: f"{h[k]:.2f}" if k in h else ""  # noqa: E731
        ofmt = lambda k: f"{o[k]:.3f}" if k in o else ""  # noqa: E731
        lines.append(
            f"| {c['task']} | {c['mechanism'].split(':')[0]} | {c['N']} x {c['T']} | "
            f"{d['expert_return_mean']:.1f} ± {d['expert_return_std']:.1f} | "
            f"{m['expert_return_mean']:.1f} ± {m['expert_return_std']:.1f} | "
            f"{c['random_return_mean']:.1f} ± {c['random_return_std']:.1f} | {fmt('markov_bc_heldout_loglik')} | "
            f"{fmt('bc_with_mode_heldout_loglik')} | {fmt('gap_per_step')} | {ofmt('accuracy')} | {ofmt('majority')} | "
            f"{(d['bytes'] + m['bytes']) / 1e6:.1f} | {c.get('expert_bars', '')} | {'yes' if c.get('shipped', True) else 'no'} | "
            f"{d.get('checksum', '')[:12]} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines + notes) + "\n")
