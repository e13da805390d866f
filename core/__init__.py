"""DynamicHOI itself, by concern.

Shared ground at the top: `errors`, `files` (atomic writes, checked `.npz` reads), `rotations`, `trajectory` (the clip type), `state` (the refinement state).
Subpackages, each importing only the shared ground and the packages listed before it:
`hand` <- `physics`, `world` <- `inputs`, `data` <- `model`, `eval` (checked by `tests/test_layout.py`).
"""
