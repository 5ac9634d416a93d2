"""JAX's persistent compilation cache, switched on by the command-line entry points.

An MJX env compiles in 30-50 s on a 2-core CPU and a closed-loop subtask program in minutes; with
the cache a second run of the same program (another seed, `make demo` after `make eval`, a resumed
training) loads the executable instead. The folder is `$CLOVER_JAX_CACHE` (default `.jax_cache` in
the working directory, the one the test suite uses; "off" disables it). Library code never turns
it on by itself: only `__main__` blocks and the test set-up call `enable_compilation_cache`.
"""
from __future__ import annotations

import contextlib
import os

OFF = ("", "0", "off", "none", "false")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Point JAX's persistent cache at `path` (default: $CLOVER_JAX_CACHE or ./.jax_cache) and
    cache every program that took >= 1 s to compile. Returns the absolute folder, or None when
    disabled."""
    import jax

    path = os.environ.get("CLOVER_JAX_CACHE", ".jax_cache") if path is None else path
    if str(path).strip().lower() in OFF:
        return None
    path = os.path.abspath(path)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


@contextlib.contextmanager
def xla_optimizations(enabled: bool):
    """Within the block, compile with XLA's backend optimisations on (the default) or mostly off
    (`jax_disable_most_optimizations`; restored afterwards). Off compiles ~30% faster and runs MJX
    physics 2-3x slower: the test suite compiles model programs that way and runs long physics
    rollouts (dataset generation, the expert sweep) with the optimisations on. The setting is part
    of the persistent cache's key, so the two kinds of executable never mix there."""
    import jax

    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", not enabled)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
