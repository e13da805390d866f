"""Gymnasium ViViDex-style DexYCB relocate tasks on MuJoCo."""
