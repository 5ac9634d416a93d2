"""Language: frozen MiniLM sentence encoder (JAX/Flax) and CALVIN-like instruction annotations.

``SentenceEncoder`` is imported lazily so that reading the annotations does not import JAX.
"""
from clover_jax.language.instructions import (  # noqa: F401
    CachedInstructionEncoder,
    UnknownTaskError,
    all_sentences,
    all_tasks,
    embed_instruction_set,
    train_instructions,
    validation_instruction,
)


def __getattr__(name):
    if name in ("SentenceEncoder", "MiniLM", "MiniLMConfig"):
        from clover_jax.language import minilm

        return getattr(minilm, name)
    raise AttributeError(f"module 'clover_jax.language' has no attribute {name!r}")
