"""MiniLM sentence-encoder benchmark: sentences/s at batch 1 and 64, and parity vs the reference fixture.

    .venv/bin/python -m benchmarks.language_encoder [--max-length 32] [--seconds 2]

Throughput counts the whole ``encode`` call (tokenisation + jitted forward + device sync) after a
warm-up call that compiles; ``forward only`` times the jitted forward on pre-tokenised ids.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from clover_jax.language.instructions import all_sentences
from clover_jax.language.minilm import SentenceEncoder

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "minilm_reference.npz"


def _rate(fn, n_per_call: int, seconds: float) -> float:
    jax.block_until_ready(fn())  # compile / warm up
    calls, t0 = 0, time.perf_counter()
    while True:
        jax.block_until_ready(fn())
        calls += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and calls >= 3:
            return calls * n_per_call / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max-length", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=2.0, help="timing window per measurement")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    args = ap.parse_args()

    t0 = time.perf_counter()
    enc = SentenceEncoder.load(max_length=args.max_length)
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); load {time.perf_counter() - t0:.2f}s; {enc}")

    pool = all_sentences()
    for b in args.batches:
        batch = [pool[i % len(pool)] for i in range(b)]
        ids, mask = enc.tokenize(batch)
        full = _rate(lambda: enc.encode(batch)["pooled"], b, args.seconds)
        fwd = _rate(lambda: enc.encode_ids(ids, mask)["pooled"], b, args.seconds)
        print(f"batch {b:4d}: encode {full:9.1f} sentences/s   forward only {fwd:9.1f} sentences/s")

    if FIXTURE.exists():
        with np.load(FIXTURE) as f:
            if int(f["max_length"]) != args.max_length:
                print(f"parity: skipped (fixture made with max_length {int(f['max_length'])})")
                return
            out = enc.encode([str(s) for s in f["sentences"]])
            pooled = np.abs(np.asarray(out["pooled"]) - f["pooled"]).max()
            idx = f["token_index"]
            m = f["mask"][idx][..., None]
            tok = np.abs(np.where(m, np.asarray(out["tokens"])[idx] - f["tokens"], 0.0)).max()
            print(
                f"parity vs sentence-transformers ({str(f['versions'])}), {len(f['sentences'])} sentences: "
                f"pooled max abs diff {pooled:.2e}, token states max abs diff {tok:.2e}"
            )
    else:
        print(f"parity: fixture {FIXTURE} not found")


if __name__ == "__main__":
    main()
