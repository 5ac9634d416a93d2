"""clover_jax: CLOVER (closed-loop visuomotor control with generative expectation) in JAX/Flax."""
__version__ = "0.1.0"
