"""Per-step trace of the first subtask of rotation-first scene-D chains under one controller row:
tool yaw / z, gripper command and width, block yaw, sub-goal index. Ad-hoc diagnostic.
python docs/results/gripper_hold/rotation_trace.py OUT.npz [--config.x=y ...]

The first `chains` chains of chain seed 0's 1000 whose first task is a rotation; every subtask runs
as a fixed 360-step scan (evaluate_chains with a record function); the npz keeps the first."""
import os
import runpy
import sys

# the same trace as grasp_trace.py with the task prefix "rotate_" (one script serves both)
sys.argv[1:1] = ["rotate_"]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "gripper_goal_label", "grasp_trace.py"),
               run_name="__main__")
