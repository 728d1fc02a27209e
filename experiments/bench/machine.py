"""What a benchmark run is measured on: host, devices, library versions, commit, load."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from pathlib import Path

import jax
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]


def device_tag() -> str:
    """'gpu' on CUDA/ROCm, else JAX's backend name ('cpu', 'tpu'): the suffix of the output files."""
    backend = jax.default_backend()
    return "gpu" if backend in ("gpu", "cuda", "rocm") else backend


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def available_memory_bytes() -> int | None:
    """Memory the benchmark may fill on JAX's device: the allocator's limit on an accelerator,
    MemAvailable on the host."""
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        try:
            return int(dev.memory_stats()["bytes_limit"])
        except Exception:
            return None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def machine_info(torch_mod) -> dict:
    info = {
        "node": platform.node(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": getattr(jax.lib, "__version__", None) or pkg_version("jaxlib"),
        "jax_backend": jax.default_backend(),
        "jax_devices": [d.device_kind for d in jax.devices()],
        "numpy": np.__version__,
        "torch": getattr(torch_mod, "__version__", None),
        "torch_device": None,
        "dynamax": pkg_version("dynamax"),
        "commit": git_commit(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        # Other work on the machine skews CPU timings (2-core developer VMs are shared).
        "load_average_at_start": load_average(),
    }
    if torch_mod is not None:
        dev = torch_device(torch_mod)
        info["torch_device"] = torch_mod.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    return info


def load_average():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def pkg_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


MEASURED_FILES = ("spffo_jax/inference/chain.py", "spffo_jax/inference/parallel.py", "experiments/bench_inference.py", "experiments/bench")


def git_commit() -> str:
    """The checkout's commit, with '+' when the E-step or the benchmark (MEASURED_FILES) differ
    from it; BENCH_COMMIT where there is no git (a copy of the tree on another machine)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", *MEASURED_FILES], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + ("+" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return os.environ.get("BENCH_COMMIT", "unknown")


def torch_device(torch):
    """The GPU when JAX runs on one (same device for the comparison), else the CPU."""
    if device_tag() == "gpu" and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")
