"""Closed-loop execution (paper Algorithm 1): sub-goal planners and the feedback controller."""
