"""Frozen inputs of the method: framewise estimators (simulated, precomputed, converters) and visual encoders."""
