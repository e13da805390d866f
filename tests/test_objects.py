"""Tests of the object catalog, the procedural meshes and the mesh helpers (core/world/objects.py)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dhoi_bench.core.world import objects as O
from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError

# Grams from shared/reference/diffusion_and_dynamics.md, typed in again here (independent of the module).
REFERENCE_MASS_G = {
    "002_master_chef_can": 414, "003_cracker_box": 411, "004_sugar_box": 514, "005_tomato_soup_can": 349,
    "006_mustard_bottle": 603, "007_tuna_fish_can": 171, "008_pudding_box": 187, "009_gelatin_box": 97,
    "010_potted_meat_can": 370, "011_banana": 66, "019_pitcher_base": 178, "021_bleach_cleanser": 1131,
    "024_bowl": 147, "025_mug": 118, "035_power_drill": 895, "036_wood_block": 729, "037_scissors": 82,
    "040_large_marker": 16, "052_extra_large_clamp": 202, "061_foam_brick": 28,
}
# DexYCB's id order (dex-ycb-toolkit), one name per id 1..21.
DEXYCB_ORDER = [
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
    "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "011_banana",
    "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug", "035_power_drill", "036_wood_block",
    "037_scissors", "040_large_marker", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
]
# Genus of each procedural shape (handles and finger rings are through-holes): Euler number = 2 - 2 genus.
GENUS = {"025_mug": 1, "019_pitcher_base": 1, "037_scissors": 2}


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(P,) generalised winding number (solid angle / 4 pi, Van Oosterom-Strackee): 1 inside, 0 outside."""
    tri = mesh.triangles[None] - points[:, None, None, :]  # (P, F, 3, 3)
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2 * np.arctan2(num, den).sum(-1) / (4 * np.pi)


def test_catalog_holds_the_20_grasped_objects_with_reference_masses():
    assert set(O.OBJECT_NAMES) == set(REFERENCE_MASS_G)
    assert len(O.OBJECT_NAMES) == 20
    for name, grams in REFERENCE_MASS_G.items():
        assert O.OBJECTS[name].mass_kg == pytest.approx(grams / 1000.0, abs=1e-12)


def test_id_table_is_dexycbs_and_catalog_ids_agree():
    assert dict(O.DEXYCB_YCB_IDS) == {i + 1: n for i, n in enumerate(DEXYCB_ORDER)}
    for spec in O.OBJECTS.values():
        assert O.name_from_ycb_id(spec.ycb_id) == spec.name
    assert O.OBJECTS["025_mug"].ycb_id == 14 and O.OBJECTS["061_foam_brick"].ycb_id == 21
    assert "051_large_clamp" not in O.OBJECTS
    with pytest.raises(O.UnknownObjectError, match="1..21"):
        O.name_from_ycb_id(22)


def test_unknown_names_raise_listing_valid_ones():
    with pytest.raises(O.UnknownObjectError, match="002_master_chef_can") as info:
        O.load_object("teapot")
    assert isinstance(info.value, DhoiError)
    with pytest.raises(O.UnknownObjectError, match="id 19"):
        O.get_spec("051_large_clamp")
    assert O.get_spec("mug") is O.OBJECTS["025_mug"]


def test_spec_validation():
    with pytest.raises(DhoiError, match="ycb_id"):
        O.ObjectSpec("025_mug", 13, (0.1, 0.1, 0.1), 0.1, False, O.SYM_NONE, "mug")
    with pytest.raises(DhoiError, match="contradicts"):
        O.ObjectSpec("025_mug", 14, (0.1, 0.1, 0.1), 0.1, True, O.SYM_NONE, "mug")
    with pytest.raises(DhoiError, match="mass_kg"):
        O.ObjectSpec("025_mug", 14, (0.1, 0.1, 0.1), -1.0, False, O.SYM_NONE, "mug")


def test_symmetry_flags():
    for name in ("002_master_chef_can", "005_tomato_soup_can", "007_tuna_fish_can", "024_bowl", "040_large_marker"):
        assert O.OBJECTS[name].symmetric and O.OBJECTS[name].symmetry == O.SYM_AXIAL
    for name in ("003_cracker_box", "008_pudding_box", "036_wood_block", "061_foam_brick"):
        assert O.OBJECTS[name].symmetric and O.OBJECTS[name].symmetry.startswith("discrete")
    for name in ("011_banana", "025_mug", "035_power_drill", "037_scissors", "019_pitcher_base"):
        assert not O.OBJECTS[name].symmetric
    in_catalog = {n for n in O.YCBV_ADDS_SYMMETRIC if n in O.OBJECTS}
    assert all(O.OBJECTS[n].symmetric for n in in_catalog)


@pytest.mark.parametrize("name", O.OBJECT_NAMES)
def test_procedural_mesh_is_a_closed_solid_of_catalog_size(name):
    mesh = O.load_object(name)
    spec = O.OBJECTS[name]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert len(mesh.split(only_watertight=False)) == 1  # one connected body
    assert mesh.euler_number == 2 - 2 * GENUS.get(name, 0)  # manifold surface of the intended topology
    np.testing.assert_allclose(mesh.extents, spec.dims_m, rtol=0.25)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6)  # origin at the bbox centre
    # Outward normals: just outside each face (along its normal) the winding number is 0, just inside it is 1.
    pick = np.random.default_rng(0).choice(len(mesh.faces), size=min(40, len(mesh.faces)), replace=False)
    centre, normal = mesh.triangles_center[pick], mesh.face_normals[pick]
    np.testing.assert_allclose(winding_number(mesh, centre + 2e-4 * normal), 0.0, atol=1e-6)
    np.testing.assert_allclose(winding_number(mesh, centre - 2e-4 * normal), 1.0, atol=1e-6)
    # The density implied by the YCB mass stays physical (foam 28 g to bleach bottle 1131 g).
    assert 50 < spec.mass_kg / mesh.volume < 3000


def test_load_object_returns_independent_copies():
    a = O.load_object("025_mug")
    a.apply_translation([1.0, 0.0, 0.0])
    b = O.load_object("025_mug")
    np.testing.assert_allclose(b.bounds.mean(axis=0), 0.0, atol=1e-6)


def test_real_mesh_overrides_procedural(tmp_path):
    real = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    path = O.write_obj(real, tmp_path / "models" / "025_mug" / "textured_simple.obj")
    assert path == O.object_mesh_path("025_mug", tmp_path)
    loaded = O.load_object("025_mug", root=tmp_path)
    assert len(loaded.vertices) == len(real.vertices)
    np.testing.assert_allclose(loaded.volume, real.volume, rtol=1e-6)
    # Objects without a real file in that root fall back to the procedural mesh.
    np.testing.assert_allclose(O.load_object("024_bowl", root=tmp_path).extents, O.OBJECTS["024_bowl"].dims_m,
                               rtol=1e-6)
    # 051_large_clamp has no procedural mesh: only a real file can provide it.
    with pytest.raises(MissingFileError, match="051_large_clamp"):
        O.load_object("051_large_clamp", root=tmp_path)
    O.write_obj(real, O.object_mesh_path("051_large_clamp", tmp_path))
    assert O.load_object("051_large_clamp", root=tmp_path).is_watertight


def test_real_textured_obj_with_uv_seams_loads_watertight(tmp_path):
    """DexYCB's textured_simple.obj gives every face corner its own `vt`; the loader must still close the mesh."""
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    lines = ["mtllib textured_simple.obj.mtl", "usemtl material_0"]
    lines += [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += [f"vt {u} {v}" for u, v in np.random.default_rng(0).random((3 * len(box.faces), 2))]
    lines += ["f " + " ".join(f"{v + 1}/{3 * k + i + 1}" for i, v in enumerate(f)) for k, f in enumerate(box.faces)]
    path = O.object_mesh_path("004_sugar_box", tmp_path)
    path.parent.mkdir(parents=True)
    path.write_text("\n".join(lines) + "\n")
    mesh = O.load_object("004_sugar_box", root=tmp_path)
    assert mesh.is_watertight and len(mesh.vertices) == 8
    assert mesh.volume == pytest.approx(0.1 * 0.2 * 0.3)


def test_broken_real_mesh_raises_format_error(tmp_path):
    path = O.object_mesh_path("011_banana", tmp_path)
    path.parent.mkdir(parents=True)
    path.write_text("# empty\n")
    with pytest.raises(FormatError, match="textured_simple.obj"):
        O.load_object("011_banana", root=tmp_path)


def test_write_dexycb_models_round_trip(tmp_path):
    names = ("003_cracker_box", "025_mug")
    paths = O.write_dexycb_models(tmp_path, names)
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == [
        f"models/{n}/textured_simple.obj" for n in names]
    back = O.load_object("025_mug", root=tmp_path)
    assert back.is_watertight
    np.testing.assert_allclose(back.volume, O.procedural_mesh("025_mug").volume, rtol=1e-5)


def test_diameter_of_unit_cube_and_rotation_invariance():
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    assert O.diameter(cube) == pytest.approx(np.sqrt(3.0), abs=1e-12)
    assert O.diameter(np.array([[0.0, 0, 0], [3.0, 4.0, 0]])) == pytest.approx(5.0)
    mesh = O.load_object("035_power_drill")
    rotated = mesh.copy().apply_transform(np.block([[Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix(),
                                                      np.ones((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    assert O.diameter(rotated) == pytest.approx(O.diameter(mesh), rel=1e-9)
    # Brute force over all vertex pairs agrees with the hull shortcut.
    v = mesh.vertices
    brute = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max()
    assert O.diameter(mesh) == pytest.approx(brute, rel=1e-12)


def test_mass_properties_of_a_box_match_the_closed_form():
    spec = O.OBJECTS["003_cracker_box"]
    a, b, c = spec.dims_m
    props = O.mass_properties(spec, O.load_object(spec.name))
    m = spec.mass_kg
    assert props.mass_kg == m and props.density == pytest.approx(m / (a * b * c))
    np.testing.assert_allclose(props.com, 0.0, atol=1e-12)
    np.testing.assert_allclose(props.inertia_com, np.diag([m * (b * b + c * c), m * (a * a + c * c),
                                                           m * (a * a + b * b)]) / 12, rtol=1e-9, atol=1e-15)


def test_mass_properties_of_a_can_and_an_offset_mesh():
    spec = O.OBJECTS["005_tomato_soup_can"]
    mesh = O.load_object(spec.name)
    r, h = spec.dims_m[0] / 2, spec.dims_m[2]
    props = O.mass_properties(spec, mesh)
    m = spec.mass_kg
    # Solid cylinder; 64-gon vs circle differs by < 0.5 %.
    np.testing.assert_allclose(np.diag(props.inertia_com), [m * (3 * r * r + h * h) / 12] * 2 + [m * r * r / 2],
                               rtol=5e-3)
    # Inertia is about the centre of mass: translating the mesh moves the com, not the inertia.
    moved = mesh.copy().apply_translation([0.2, -0.1, 0.05])
    props2 = O.mass_properties(spec, moved)
    np.testing.assert_allclose(props2.com, props.com + [0.2, -0.1, 0.05], atol=1e-12)
    np.testing.assert_allclose(props2.inertia_com, props.inertia_com, rtol=1e-6, atol=1e-12)


def test_mass_properties_reject_open_mesh():
    mesh = O.load_object("003_cracker_box")
    mesh.update_faces(np.arange(len(mesh.faces)) != 0)
    with pytest.raises(DhoiError, match="watertight"):
        O.mass_properties(O.OBJECTS["003_cracker_box"], mesh)


def test_surface_sampling_is_deterministic_and_on_the_surface():
    mesh = O.load_object("024_bowl")
    p1 = O.sample_surface_points(mesh, 500, seed=3)
    p2 = O.sample_surface_points(O.load_object("024_bowl"), 500, seed=3)
    assert p1.shape == (500, 3)
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(p1, O.sample_surface_points(mesh, 500, seed=4))
    # On the surface and area-uniform: on a 1 x 1 x 4 box every point has a coordinate on a face, and the four
    # long sides hold 16/18 of the area.
    box = trimesh.creation.box(extents=(1.0, 1.0, 4.0))
    pts = O.sample_surface_points(box, 20000, seed=0)
    on_face = np.isclose(np.abs(pts) / [0.5, 0.5, 2.0], 1.0, atol=1e-12)
    assert on_face.any(axis=1).all() and (np.abs(pts) <= np.array([0.5, 0.5, 2.0]) + 1e-12).all()
    side = np.abs(pts[:, 2]) < 2 - 1e-9
    assert side.mean() == pytest.approx(16 / 18, abs=0.01)
    with pytest.raises(DhoiError):
        O.sample_surface_points(mesh, 0)


def test_keypoints_are_box_corners_then_centre():
    box = trimesh.creation.box(extents=(2.0, 4.0, 6.0))
    box.apply_translation([1.0, 0.0, 0.0])
    kp = O.keypoints(box)
    assert kp.shape == (9, 3)
    np.testing.assert_allclose(kp[0], [0, -2, -3])
    np.testing.assert_allclose(kp[7], [2, 2, 3])
    np.testing.assert_allclose(kp[1], [0, -2, 3])  # bit 0 -> z
    np.testing.assert_allclose(kp[4], [2, -2, -3])  # bit 2 -> x
    np.testing.assert_allclose(kp[8], [1, 0, 0])
    assert len(np.unique(kp[:8], axis=0)) == 8
