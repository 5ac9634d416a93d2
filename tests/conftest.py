"""Shared test set-up: JAX's persistent compilation cache so MJX envs compile once per machine."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from clover_jax.compile_cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache(os.environ.get("CLOVER_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")))
