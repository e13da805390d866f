"""DynamicHOI itself: hand model, rotations, dynamics, contact, prior, diffusion model, losses, metrics, data."""
