"""Test-session settings.

Compiled programs are kept in a persistent JAX cache inside the checkout (.jax_cache/, not
tracked): many tests compile the same small programs (the same MJX rollout, the same tiny
fit) in different processes or under different jit wrappers, and XLA's compile is most of
their time on a CPU. A fresh clone starts with an empty cache, so CI measures a cold run.
"""

import os
from pathlib import Path

_CACHE = Path(__file__).resolve().parents[1] / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# The shared cache of precomputed constraint features (spffo/features.py): one fresh one per
# test session, so that a test counting precomputes never reads an earlier session's.
import tempfile  # noqa: E402

os.environ["SPFFO_CACHE_DIR"] = tempfile.mkdtemp(prefix="spffo-test-cache-")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))
# The CPU client now, so that a test calling `spffo experiment` in-process finds JAX running and
# leaves this worker's cores alone (cli.pin_if_lapack_can_deadlock pins only a fresh process).
jax.devices()


# Where a module's time is XLA compiling MJX programs that then run a few steps, LLVM's
# optimisation passes cost more than they save: those modules compile with
# `jax_disable_most_optimizations` (backend optimisation level 0, no expensive LLVM passes;
# measured on the 2-core CPU: test_biped 55 -> 41 s, test_sharding 29 -> 19 s). Modules that fit
# for hundreds of epochs keep the optimised build, which runs them up to 3x faster (the
# recovery fits of test_spffo: 36 s optimised, 99 s not). SPFFO_TEST_OPTIMISED=1 optimises all.
_COMPILE_BOUND_MODULES = {"test_biped", "test_sharding", "test_experiment", "test_envs", "test_commands",
                          "test_stages", "test_option_gail", "test_cli", "test_demos", "test_fidelity"}


@pytest.fixture(scope="module", autouse=True)
def _xla_optimisation(request):
    name = request.module.__name__.rsplit(".", 1)[-1]
    quick = name in _COMPILE_BOUND_MODULES and os.environ.get("SPFFO_TEST_OPTIMISED", "0") != "1"
    jax.config.update("jax_disable_most_optimizations", quick)
    yield
    jax.config.update("jax_disable_most_optimizations", False)
