"""Write an ensemble of trained IDMs as one self-describing model folder (beyond the paper's recipe).

    python -m experiments.export_ensemble --members checkpoints/policy_idm_self_cpu,runs/a,runs/b \
        --dst checkpoints/policy_idm_ens3_cpu

The members (training runs or model folders, each at its latest step, EMA parameters) must share
one architecture, the control settings and the training data; the folder loads with
`clover_jax.training.checkpoint.load_model_from_checkpoint` as a `PolicyEnsemble`, which every
script that takes an IDM checkpoint accepts (see clover_jax.models.ensemble).

    python -m experiments.export_ensemble --member_of checkpoints/policy_idm_ens3_cpu --index 1 --dst DIR

writes one member of an exported ensemble back out as a model folder of its own (to fine-tune it).
"""
from __future__ import annotations

import argparse
import os

from clover_jax.models.ensemble import export_ensemble, export_member


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--members", default="", help="comma-separated IDM checkpoints (>= 2)")
    p.add_argument("--member_of", default="", help="an exported ensemble folder: write its member --index instead")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--dst", required=True, help="new, empty folder to write")
    a = p.parse_args(argv)
    if bool(a.members) == bool(a.member_of):
        p.error("give either --members (build an ensemble) or --member_of (write one member out)")
    if a.member_of:
        meta = export_member(a.member_of, a.index, a.dst)
        print(f"wrote member {a.index} of {a.member_of} to {os.path.abspath(a.dst)} ({meta['exported_from']})")
        return
    members = [m.strip() for m in a.members.split(",") if m.strip()]
    meta = export_ensemble(members, a.dst)
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(a.dst) for f in fs)
    print(f"exported an ensemble of {len(members)} IDMs to {os.path.abspath(a.dst)} ({size / 1e6:.1f} MB): "
          + ", ".join(f"{m['path']} (step {m['step']})" for m in meta["ensemble_members"]))


if __name__ == "__main__":
    main()
