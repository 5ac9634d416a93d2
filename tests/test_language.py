"""Language: MiniLM JAX port vs the sentence-transformers reference, and the instruction annotations."""
from pathlib import Path

import numpy as np
import pytest

from clover_jax.language import instructions as I

FIXTURE = Path(__file__).parent / "fixtures" / "minilm_reference.npz"

CANONICAL_TASKS = [
    "rotate_red_block_right", "rotate_red_block_left", "rotate_blue_block_right", "rotate_blue_block_left",
    "rotate_pink_block_right", "rotate_pink_block_left", "push_red_block_right", "push_red_block_left",
    "push_blue_block_right", "push_blue_block_left", "push_pink_block_right", "push_pink_block_left",
    "move_slider_left", "move_slider_right", "open_drawer", "close_drawer",
    "lift_red_block_table", "lift_red_block_slider", "lift_red_block_drawer",
    "lift_blue_block_table", "lift_blue_block_slider", "lift_blue_block_drawer",
    "lift_pink_block_table", "lift_pink_block_slider", "lift_pink_block_drawer",
    "place_in_slider", "place_in_drawer", "push_into_drawer", "stack_block", "unstack_block",
    "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led",
]


@pytest.fixture(scope="module")
def ref():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def encoder(ref):
    pytest.importorskip("tokenizers")
    pytest.importorskip("safetensors")
    from clover_jax.language.minilm import SentenceEncoder

    try:
        return SentenceEncoder.load(max_length=int(ref["max_length"]))
    except FileNotFoundError as e:  # weights package not installed: `make install` brings it
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def ref_out(encoder, ref):
    sentences = [str(s) for s in ref["sentences"]]
    return {k: np.asarray(v) for k, v in encoder.encode(sentences).items()}


# ---------------------------------------------------------------------------------------- encoder
def test_tokenizer_matches_reference(encoder, ref):
    ids, mask = encoder.tokenize([str(s) for s in ref["sentences"]])
    np.testing.assert_array_equal(ids, ref["input_ids"])
    np.testing.assert_array_equal(mask, ref["mask"])
    assert mask[-1].all(), "the long sentence should be truncated to max_length"


def test_pooled_parity(ref_out, ref):
    diff = np.abs(ref_out["pooled"] - ref["pooled"]).max()
    assert diff < 1e-5, f"pooled max abs diff vs sentence-transformers {diff:.2e}"


def test_token_state_parity(ref_out, ref):
    idx = ref["token_index"]
    m = ref["mask"][idx][..., None]
    diff = np.abs(np.where(m, ref_out["tokens"][idx] - ref["tokens"], 0.0)).max()
    # token states are O(1-6) in size; 1e-5 absolute is ~1e-6 relative
    assert diff < 2e-5, f"last-layer token states max abs diff {diff:.2e}"


def test_shapes_dtypes_mask(encoder):
    out = encoder.encode(["open the drawer", "go", "stack the blocks"])
    L = encoder.max_length
    assert out["tokens"].shape == (3, L, 384) and out["tokens"].dtype == np.float32
    assert out["mask"].shape == (3, L) and out["mask"].dtype == bool
    assert out["pooled"].shape == (3, 384) and out["pooled"].dtype == np.float32
    mask = np.asarray(out["mask"])
    assert mask.sum(1).tolist() == [5, 3, 5]  # [CLS] words [SEP]
    assert mask[:, 0].all()
    tokens = np.asarray(out["tokens"])
    assert np.all(tokens[~mask] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out["pooled"]), axis=1), 1.0, atol=1e-5)
    single = encoder.encode("open the drawer")  # a bare string is a batch of one
    assert single["pooled"].shape == (1, 384)


def test_deterministic_and_batch_independent(encoder):
    sents = ["push the blue block to the left", "turn off the led", "close the drawer"]
    a = np.asarray(encoder.encode(sents)["pooled"])
    b = np.asarray(encoder.encode(sents)["pooled"])
    np.testing.assert_array_equal(a, b)
    for i, s in enumerate(sents):
        one = encoder.encode([s])
        np.testing.assert_allclose(np.asarray(one["pooled"][0]), a[i], atol=1e-6)
    # order within the batch must not matter either
    rev = np.asarray(encoder.encode(sents[::-1])["pooled"])[::-1]
    np.testing.assert_allclose(rev, a, atol=1e-6)


def test_paraphrases_closer_than_other_tasks(encoder):
    v = np.asarray(encoder.encode(["open the drawer", "pull the drawer open", "turn on the led"])["pooled"])
    assert v[0] @ v[1] > v[0] @ v[2]


@pytest.mark.parametrize(
    "bad, err",
    [([], ValueError), ([""], ValueError), (["ok", "   "], ValueError), ([3], TypeError),
     (["ok", None], TypeError), (42, TypeError), (b"bytes", TypeError)],
)
def test_bad_input(encoder, bad, err):
    with pytest.raises(err):
        encoder.encode(bad)


def test_missing_model_files(tmp_path):
    from clover_jax.language.minilm import SentenceEncoder

    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        SentenceEncoder.load(path=tmp_path)


def test_cached_embeddings_and_new_sentences(encoder):
    tasks = ["open_drawer", "turn_on_led"]
    cache = I.embed_instruction_set(encoder, tasks=tasks)
    assert set(cache) == set(I.all_sentences("all", tasks))
    row = cache[I.validation_instruction("open_drawer")]
    assert row["tokens"].shape == (encoder.max_length, 384) and row["pooled"].shape == (384,)
    cached = I.CachedInstructionEncoder(encoder, tasks=tasks)
    new = "please open that drawer for me"
    out = cached.encode([I.train_instructions("turn_on_led")[0], new])
    direct = np.asarray(encoder.encode([new])["pooled"][0])
    np.testing.assert_allclose(out["pooled"][1], direct, atol=1e-6)  # new sentence went through the encoder
    np.testing.assert_array_equal(out["pooled"][0], cache[I.train_instructions("turn_on_led")[0]]["pooled"])
    assert new in cached.cache


# ---------------------------------------------------------------------------------------- annotations
def test_task_list_is_canonical():
    assert list(I.all_tasks()) == CANONICAL_TASKS


def test_paraphrase_counts():
    counts = [len(I.train_instructions(t)) for t in CANONICAL_TASKS]
    assert all(8 <= c <= 14 for c in counts), counts
    assert sum(counts) >= 300


def test_validation_held_out_for_all_tasks():
    norm = lambda s: " ".join(s.lower().split())  # noqa: E731 - the tokenizer lowercases
    train = {norm(s) for t in CANONICAL_TASKS for s in I.train_instructions(t)}
    vals = [I.validation_instruction(t) for t in CANONICAL_TASKS]
    assert all(isinstance(v, str) and v.strip() for v in vals)
    assert len({norm(v) for v in vals}) == len(vals)
    leaked = [v for v in vals if norm(v) in train]
    assert not leaked, f"validation sentences found in training data: {leaked}"


def test_no_training_sentence_shared_between_tasks():
    seen = {}
    for t in CANONICAL_TASKS:
        for s in I.train_instructions(t):
            assert seen.setdefault(s.lower(), t) == t, f"{s!r} in {seen[s.lower()]} and {t}"


def test_unknown_task_error():
    with pytest.raises(KeyError) as ei:
        I.train_instructions("open_door")
    msg = str(ei.value)
    assert "open_door" in msg and "open_drawer" in msg and "turn_off_led" in msg
    with pytest.raises(KeyError, match="valid tasks"):
        I.validation_instruction("lift_green_block_table")
