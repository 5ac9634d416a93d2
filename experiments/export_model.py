"""Export a training run's latest checkpoint as a compact, self-describing model folder.

    python -m experiments.export_model --src runs/policy --dst checkpoints/policy_idm_cpu [--step N]

The folder holds the EMA parameters and the metadata (config, builder, parameter shapes, dataset
statistics); `clover_jax.training.checkpoint.load_model_from_checkpoint(dst)` rebuilds the model.
This is what the committed checkpoints under checkpoints/ are.
"""
from __future__ import annotations

import argparse
import os

from clover_jax.training.checkpoint import export_model, resolve_checkpoint_dir


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--src", required=True, help="training workdir (with checkpoints/) or a checkpoints folder")
    p.add_argument("--dst", required=True, help="new, empty folder to write")
    p.add_argument("--step", type=int, default=None, help="step to export (default: the latest)")
    a = p.parse_args(argv)
    src = resolve_checkpoint_dir(a.src, "--src")
    step = export_model(src, a.dst, a.step)
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(a.dst) for f in fs)
    print(f"exported step {step} of {os.path.abspath(src)} to {os.path.abspath(a.dst)} ({size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
