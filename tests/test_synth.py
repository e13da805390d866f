"""The synthetic grasp-and-relocate generator: contact geometry, physical plausibility, determinism, coverage."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dhoi_bench.core.hand.anchors import anchor_vertex_ids
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.world.objects import OBJECT_NAMES, load_object
from dhoi_bench.core.world.synth import SynthConfig, generate, make_camera_rig, make_sequence, object_assignment, s0_split

CFG = SynthConfig(subjects=3, sequences=5, seed=3)
_LAYERS = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}


def _seq(obj: str, subject: int = 2, index: int = 1, cfg: SynthConfig = CFG):
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    return make_sequence(cfg, _LAYERS.__getitem__, subject, index, obj, cams)


def _hand_verts(seq) -> np.ndarray:
    layer = _LAYERS[seq.side]
    F = seq.num_frames
    with torch.no_grad():
        out = layer(torch.as_tensor(seq.mano_pose[:, :3]), torch.as_tensor(seq.mano_pose[:, 3:]),
                    torch.as_tensor(seq.betas).expand(F, 10), torch.as_tensor(seq.mano_trans))
    return out.verts.numpy()


def _exact_signed(mesh, T_world_obj, x_world):
    """Exact signed distance (trimesh: positive inside), returned with our sign: negative inside."""
    local = (x_world - T_world_obj[:3, 3]) @ T_world_obj[:3, :3]
    return -trimesh.proximity.signed_distance(mesh, local)


@pytest.mark.parametrize("obj,subject,index", [("025_mug", 2, 1), ("005_tomato_soup_can", 0, 2),
                                               ("003_cracker_box", 1, 3), ("010_potted_meat_can", 2, 0)])
def test_contact_geometry_and_plausibility(obj, subject, index):
    seq = _seq(obj, subject, index)
    F = seq.num_frames
    assert 60 <= F <= 150 and seq.contact.any()
    mesh = load_object(obj)
    verts = _hand_verts(seq)
    anchors = anchor_vertex_ids(_LAYERS[seq.side].model)
    contact_frames = np.flatnonzero(seq.contact)
    for t in contact_frames[:: max(1, len(contact_frames) // 4)]:
        d = _exact_signed(mesh, seq.object_pose[t], verts[t])
        da = d[anchors]
        assert (np.abs(da) <= 0.005).sum() >= 2, f"frame {t}: fewer than 2 anchors within 5 mm ({da})"
        assert d.min() > -0.005, f"frame {t}: hand penetrates the object by {-d.min() * 1000:.1f} mm"
    # Without contact the object rests on the table (lowest point at z = 0) and does not move.
    world = np.einsum("fij,pj->fpi", seq.object_pose[:, :3, :3], np.asarray(mesh.vertices)) + seq.object_pose[:, None, :3, 3]
    lowest = world[..., 2].min(axis=1)
    free = ~seq.contact
    np.testing.assert_allclose(lowest[free], 0.0, atol=1e-6)
    moved = np.abs(np.diff(seq.object_pose, axis=0)).max(axis=(1, 2)) > 1e-9
    assert not np.any(moved & free[1:] & free[:-1]), "object moved between two frames without contact"
    assert lowest[seq.contact].min() > -1e-6, "object pushed into the table"
    # The hand never goes through the table.
    assert verts[..., 2].min() > -0.005


def test_deterministic_under_seed():
    a, b = _seq("025_mug"), _seq("025_mug")
    for name in ("mano_pose", "mano_trans", "object_pose", "contact", "betas"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = _seq("025_mug", cfg=SynthConfig(subjects=3, sequences=5, seed=4))
    assert not np.allclose(a.mano_trans[: min(len(a.mano_trans), len(c.mano_trans))],
                           c.mano_trans[: min(len(a.mano_trans), len(c.mano_trans))])


def test_default_dataset_covers_every_object_in_train_and_test():
    cfg = SynthConfig()
    objs = object_assignment(cfg)
    for split in ("train", "test"):
        names = {o for (s, i), o in objs.items() if s0_split(s, i) == split}
        assert names == set(OBJECT_NAMES), f"{split} misses {set(OBJECT_NAMES) - names}"


def test_generate_yields_both_sides_and_grasp_types():
    seqs = list(generate(SynthConfig(subjects=2, sequences=4, seed=1, left_fraction=0.5), _LAYERS.__getitem__))
    assert len(seqs) == 8
    assert {s.side for s in seqs} == {"right", "left"}
    assert len({s.object_name for s in seqs}) >= 4
