"""Test-wide settings: CPU, fast-compiling XLA flags and a persistent compilation cache (compilation
dominates CPU test time)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "dreamsteer_jax", "jax_cache")
)

# Tests are compile-bound on CPU: without LLVM's optimisation passes the whole suite compiled cold
# (empty cache, 2 cores, run alone) took 931 s instead of 1,380 s, and warm 518 s instead of 512 s (session 42).
# Appended, so a user's own XLA_FLAGS are kept; the package adds its flag after these.
_flags = os.environ.get("XLA_FLAGS", "")
for _flag in ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true"):
    if _flag.split("=")[0] not in _flags:
        _flags = f"{_flags} {_flag}".strip()
os.environ["XLA_FLAGS"] = _flags

import dreamsteer_jax  # noqa: E402,F401  (sets XLA flags before the backend starts)
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``slow`` (minutes of CPU compilation each) run only with DREAMSTEER_SLOW_TESTS=1
    or when selected with ``-m slow``; the default suite stays inside CI's 15-minute budget."""
    import pytest

    if os.environ.get("DREAMSTEER_SLOW_TESTS") == "1" or "slow" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="slow: set DREAMSTEER_SLOW_TESTS=1 (or -m slow) to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
