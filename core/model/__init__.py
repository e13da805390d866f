"""The refinement model: residual-shift diffusion, the network, training and inference, classical baselines."""
