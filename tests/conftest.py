"""Shared test set-up: JAX's persistent compilation cache so MJX envs compile once per machine."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Most tests compile far more than they run: XLA's backend optimisations off compiles ~30% faster.
# The long physics rollouts (dataset generation, the expert sweep) switch them back on for their
# own programs (clover_jax.compile_cache.xla_optimizations). JAX_DISABLE_MOST_OPTIMIZATIONS=0 runs
# everything optimised.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

from clover_jax.compile_cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache(os.environ.get("CLOVER_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")))
