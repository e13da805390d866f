"""The K = 6 contact anchors of the hand (5 fingertips + palm centre) and the palm frame.

Glossary: V mesh vertices, J = 16 MANO joints (MANO order), K = 6 anchors.

Anchors are mesh vertices: the five fingertip vertices of the chosen tip convention (thumb, index, middle, ring,
little) and a palm-centre vertex, the palm-side vertex of the wrist part closest to the palm's normal line through
the centroid of the wrist and the four finger MCP joints. Each anchor moves rigidly with its dominant skinning
joint (the link it belongs to in the articulated dynamics model).
"""
from __future__ import annotations

import numpy as np

ANCHOR_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little", "palm")

# MANO joint indices (MANO order: 0 wrist; 1-3 index; 4-6 middle; 7-9 little; 10-12 ring; 13-15 thumb).
WRIST = 0
MCP = {"index": 1, "middle": 4, "little": 7, "ring": 10, "thumb": 13}
FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "little": (7, 8, 9), "ring": (10, 11, 12),
                 "thumb": (13, 14, 15)}


def palm_frame(joints16: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Palm centre and orthonormal palm frame from the 16 MANO joints.

    Args:
        joints16: (..., 16, 3) joint positions [m].
        side: "right" or "left".

    Returns:
        centre (..., 3): centroid of the wrist and the 4 finger MCP joints.
        axes (..., 3, 3): columns (u, n, r): u wrist -> middle MCP (finger direction), n palm normal pointing
        out of the palm (the side the fingers curl to), r = n x u. For a right hand, r points from the little
        towards the index finger; the left hand is the mirror image.
    """
    j = np.asarray(joints16, dtype=np.float64)
    ids = [WRIST, MCP["index"], MCP["middle"], MCP["ring"], MCP["little"]]
    centre = j[..., ids, :].mean(axis=-2)
    u = j[..., MCP["middle"], :] - j[..., WRIST, :]
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    across = j[..., MCP["index"], :] - j[..., MCP["little"], :]
    # Right hand, palm towards the viewer, fingers up: the index is to the viewer's right, so the palm normal
    # is across x u; the left hand is mirrored.
    n = np.cross(across, u) if side == "right" else np.cross(u, across)
    n = n - (n * u).sum(-1, keepdims=True) * u
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    r = np.cross(u, n)
    return centre, np.stack([u, n, r], axis=-1)


def palm_vertex_id(verts: np.ndarray, weights: np.ndarray, joints16: np.ndarray, side: str) -> int:
    """Palm-centre vertex: among palm-side vertices of the wrist part, the one nearest the palm normal line.

    Args:
        verts: (V, 3) rest (or any) pose vertices [m]; weights (V, 16) skinning weights; joints16 (16, 3).
    """
    centre, axes = palm_frame(joints16, side)
    n = axes[:, 1]
    rel = verts - centre
    along = rel @ n
    perp = np.linalg.norm(rel - along[:, None] * n, axis=1)
    candidates = (weights.argmax(axis=1) == WRIST) & (along > 0)
    if not candidates.any():
        candidates = along > 0
    score = np.where(candidates, perp, np.inf)
    return int(np.argmin(score))


def anchor_vertex_ids(model, tip_convention: str = "manopth") -> np.ndarray:
    """(6,) vertex ids of the anchors of a `ManoModel`: 5 tips (T, I, M, R, L) of the convention, palm centre."""
    from dhoi_bench.core.hand.mano import TIP_IDS

    tips = np.asarray(TIP_IDS[tip_convention], dtype=np.int64)
    J = model.J_regressor @ model.v_template
    palm = palm_vertex_id(model.v_template, model.weights, J, model.side)
    return np.concatenate([tips, [palm]])


def anchor_links(model, ids: np.ndarray) -> np.ndarray:
    """(K,) the dominant skinning joint (link) of each anchor vertex."""
    return np.asarray(model.weights, dtype=np.float64)[np.asarray(ids)].argmax(axis=1)
