"""Env steps/s of the nine SPFFO tasks on MJX: vmapped envs, a jitted `lax.scan` of steps.

    .venv/bin/python experiments/bench_envs.py --out results                   # 16 envs on CPU
    python experiments/bench_envs.py --out results --batch-sizes 1024 4096     # on a GPU

Actions are uniform random in [-1, 1] (drawn inside the scan, as Brax's own benchmarks do),
no resets: a fallen env keeps stepping, which costs the same. Steps/s = envs * steps / wall
time of one timed scan after two warm-up calls (compile excluded, reported apart).
Results go to OUT/bench_envs_<cpu|gpu>.{json,md}, rewritten after every row.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import jax

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402

# Brax's reference figures on an H200 (random actions, lax.scan of 100 steps, 4096 envs).
REFERENCE = {"ant": 1.47e6, "humanoid": 0.94e6}


def device_tag() -> str:
    return "gpu" if jax.default_backend() in ("gpu", "cuda", "rocm") else jax.default_backend()


def time_env(env, num_envs: int, num_steps: int, seed: int = 0) -> dict:
    """{'steps_per_s', 'compile_s'} of `num_envs` vmapped envs over a scan of `num_steps`."""
    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run(state, key):
        def body(carry, _):
            s, k = carry
            k, sub = jax.random.split(k)
            act = jax.random.uniform(sub, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return (jax.vmap(env.step)(s, act), k), ()

        return jax.lax.scan(body, (state, key), None, length=num_steps)[0]

    t0 = time.perf_counter()
    carry = (reset(jax.random.split(jax.random.PRNGKey(seed), num_envs)), jax.random.PRNGKey(seed + 1))
    # Two warm-up calls: a stepped state can differ from a reset one in weak types.
    carry = jax.block_until_ready(run(*carry))
    compile_s = time.perf_counter() - t0
    carry = jax.block_until_ready(run(*carry))
    t0 = time.perf_counter()
    jax.block_until_ready(run(*carry))
    wall = time.perf_counter() - t0
    return {"steps_per_s": num_envs * num_steps / wall, "compile_s": compile_s, "wall_s": wall}


def write(out: Path, meta: dict, rows: list[dict]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tag = device_tag()
    (out / f"bench_envs_{tag}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2) + "\n")
    lines = [
        f"# MJX env steps/s: {meta['device']} ({tag})",
        "",
        f"- date {meta['date']}; python {meta['python']}, jax {meta['jax']}, mujoco {meta['mujoco']}, brax {meta['brax']}",
        f"- command: `{meta['command']}`",
        f"- random actions, `lax.scan` of {meta['steps']} control steps of vmapped envs, no resets; "
        "steps/s = envs x steps / wall time of one timed scan (compile excluded)",
        "- control step = the task's frame_skip physics steps (dt column)",
        "",
        "| task | envs | control dt (s) | env steps/s | physics steps/s | compile+first call (s) | reference |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("status") != "ok":
            lines.append(f"| {r['task']} | {r['envs']} | | {r['status']} | | | |")
            continue
        ref = REFERENCE.get(r["task"]) if r["envs"] == 4096 else None
        ref_txt = f"Brax on H200: {ref / 1e6:.2f}M" if ref else ""
        lines.append(
            f"| {r['task']} | {r['envs']} | {r['dt']:.4f} | {r['steps_per_s']:,.0f} | "
            f"{r['steps_per_s'] * r['frame_skip']:,.0f} | {r['compile_s']:.1f} | {ref_txt} |"
        )
    (out / f"bench_envs_{tag}.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results")
    p.add_argument("--tasks", nargs="+", default=list(envs.NAMES), choices=envs.NAMES)
    p.add_argument("--batch-sizes", nargs="+", type=int, default=None,
                   help="vmapped envs per row (default: 16 on CPU, 1024 and 4096 on an accelerator)")
    p.add_argument("--steps", type=int, default=100, help="control steps per timed scan (default 100)")
    p.add_argument("--max-seconds", type=float, default=3600.0, help="skip the remaining rows after this")
    opts = p.parse_args(argv)
    sizes = opts.batch_sizes or ([16] if jax.default_backend() == "cpu" else [1024, 4096])
    if min(sizes) < 1 or opts.steps < 1:
        p.error("--batch-sizes and --steps must be positive")

    import brax
    import mujoco

    meta = {
        "device": jax.devices()[0].device_kind,
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "brax": brax.__version__,
        "steps": opts.steps,
        "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
    }
    start = time.perf_counter()
    rows: list[dict] = []
    for task in opts.tasks:
        env = envs.make(task)
        for n in sizes:
            row = {"task": task, "envs": n, "dt": float(env.dt), "frame_skip": int(getattr(env, "_n_frames", 1))}
            if time.perf_counter() - start > opts.max_seconds:
                row["status"] = "skipped (time)"
            else:
                try:
                    row.update(time_env(env, n, opts.steps), status="ok")
                except Exception as err:  # one task failing must not lose the others' rows
                    row["status"] = f"failed: {type(err).__name__}: {str(err)[:120]}"
            rows.append(row)
            msg = f"{row['steps_per_s']:12,.0f} steps/s, compile {row['compile_s']:.1f}s" if row["status"] == "ok" else row["status"]
            print(f"[{time.perf_counter() - start:6.0f}s] {task:16s} {n:6d} envs: {msg}", flush=True)
            write(Path(opts.out), meta, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
