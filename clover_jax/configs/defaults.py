"""The committed models a script uses when none is named: one place to change them.

IDM_CHECKPOINT is the best measured feedback policy on this project's CPU default (the tool-pose
read-out and the query-consistency loss, beyond the paper's recipe; see docs/RESULTS.md).
Before 2026-12-20 it was checkpoints/policy_idm_cpu (the paper's recipe with augmentation):
a result whose command names no IDM and predates the change reproduces with that path given
explicitly (every report records the checkpoints it ran).
"""
IDM_CHECKPOINT = "checkpoints/policy_idm_self_cpu"
BC_CHECKPOINT = "checkpoints/policy_bc_v3_cpu"  # trained on the same data (version 3) as IDM_CHECKPOINT
PLANNER_CHECKPOINT = "checkpoints/planner_cpu"
