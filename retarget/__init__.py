"""Retargeting of MANO hand-object trajectories onto the Adroit hand with mink IK."""
