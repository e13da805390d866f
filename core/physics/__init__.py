"""The paper's physics (Sec. 3.3-3.4): generalized coordinates, hand inverse dynamics, object Newton-Euler,
contact and active actuation, the Student-t prior, the dynamics losses and their training-time terms."""
