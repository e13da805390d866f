"""Evaluation: the paper's metrics, scoring of trajectory sources, calibration of simulated estimators."""
