"""The 20 DexYCB objects: catalog (ids, sizes, masses, symmetries), procedural meshes and mesh helpers.

Glossary: V vertices, F faces, N sampled points, K keypoints (9 = 8 box corners + centre).
Units: metres, kilograms, kg m^2.

Canonical object frame of every *procedural* mesh: origin at the centre of the axis-aligned bounding box,
z up (the axis of revolution of cans, bottles, bowl, mug, pitcher and marker; the thin axis of the flat objects:
pudding and gelatin boxes, banana, scissors, clamp), extents `ObjectSpec.dims_m` along (x, y, z).
A real DexYCB mesh (`ROOT/models/<name>/textured_simple.obj`, metres) keeps the frame it was modelled in.

Sizes are approximate outer dimensions of the YCB objects (YCB object set listing, rounded to mm); masses come
from the YCB list in `shared/reference/diffusion_and_dynamics.md`. The procedural meshes are stand-ins
for tests and the built-in world when the licensed dataset is absent: watertight, consistently wound, positive
volume, one connected body, bounding box within 3% of `dims_m` (exact for boxes, cans and bottles).
"""
from __future__ import annotations

import functools
import itertools
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import trimesh
from scipy.spatial.distance import pdist

from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError, check_shape

# DexYCB `meta.yml` `ycb_ids` (1..21) -> YCB name; the label value of each object in `seg` is the same id.
DEXYCB_YCB_IDS: Mapping[int, str] = MappingProxyType({
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
})
# Objects PoseCNN / DenseFusion score with ADD-S on YCB-Video (texture-blind shape symmetry); kept for comparison.
YCBV_ADDS_SYMMETRIC: frozenset[str] = frozenset(
    {"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"})

SYM_NONE = "none"
SYM_AXIAL = "continuous about z (axis of revolution); labels and caps ignored"
SYM_BOX = "discrete: 180 deg about x, y and z (box, D2)"
SYM_SQUARE_BOX = "discrete: 90 deg about z, 180 deg about x and y (square cross-section box, D4)"
SYM_FLIP = "discrete: approximately 180 deg about the long axis y (flat object flipped over)"

SHAPES = ("cylinder", "box", "bottle", "bowl", "mug", "pitcher", "banana", "drill", "scissors", "clamp")


class UnknownObjectError(ValidationError):
    """An object name or DexYCB id that the catalog does not know."""


@dataclass(frozen=True)
class ObjectSpec:
    """One catalog object.

    Attributes:
        name: YCB name with its number, e.g. "025_mug".
        ycb_id: DexYCB id (1..21) as in `meta.yml` `ycb_ids` and the `seg` labels.
        dims_m: (3,) outer extents [m] along the canonical x, y, z of the procedural mesh.
        mass_kg: mass [kg].
        symmetric: whether ADD-S (closest-point distance) instead of ADD scores this object's pose.
        symmetry: which symmetry, in words (one of the SYM_* strings).
        shape: the procedural builder (one of SHAPES).
    """

    name: str
    ycb_id: int
    dims_m: tuple[float, float, float]
    mass_kg: float
    symmetric: bool
    symmetry: str
    shape: str

    def __post_init__(self) -> None:
        if DEXYCB_YCB_IDS.get(self.ycb_id) != self.name:
            raise ValidationError(f"ObjectSpec {self.name!r}: ycb_id {self.ycb_id} is "
                                  f"{DEXYCB_YCB_IDS.get(self.ycb_id)!r} in DexYCB's id table")
        if len(self.dims_m) != 3 or not all(np.isfinite(d) and 0 < d < 1 for d in self.dims_m):
            raise ValidationError(f"ObjectSpec {self.name!r}: dims_m must be 3 sizes in (0, 1) m, got {self.dims_m}")
        if not (np.isfinite(self.mass_kg) and 0 < self.mass_kg < 10):
            raise ValidationError(f"ObjectSpec {self.name!r}: mass_kg must be in (0, 10), got {self.mass_kg}")
        if self.symmetric != (self.symmetry != SYM_NONE):
            raise ValidationError(f"ObjectSpec {self.name!r}: symmetric={self.symmetric} contradicts "
                                  f"symmetry={self.symmetry!r}")
        if self.shape not in SHAPES:
            raise ValidationError(f"ObjectSpec {self.name!r}: shape {self.shape!r} not one of {SHAPES}")

    @property
    def short_name(self) -> str:
        """Name without the YCB number, e.g. "mug"."""
        return self.name.split("_", 1)[1]


def _spec(name: str, dims_mm: tuple[float, float, float], mass_g: float, symmetry: str, shape: str) -> ObjectSpec:
    ycb_id = {v: k for k, v in DEXYCB_YCB_IDS.items()}[name]
    return ObjectSpec(name, ycb_id, tuple(d / 1000.0 for d in dims_mm), mass_g / 1000.0,
                      symmetry != SYM_NONE, symmetry, shape)


_CATALOG = (  # name, (x, y, z) mm, mass g, symmetry, shape
    _spec("002_master_chef_can", (102, 102, 139), 414, SYM_AXIAL, "cylinder"),
    _spec("003_cracker_box", (158, 60, 210), 411, SYM_BOX, "box"),
    _spec("004_sugar_box", (89, 38, 175), 514, SYM_BOX, "box"),
    _spec("005_tomato_soup_can", (66, 66, 101), 349, SYM_AXIAL, "cylinder"),
    _spec("006_mustard_bottle", (85, 50, 175), 603, SYM_NONE, "bottle"),
    _spec("007_tuna_fish_can", (85, 85, 33), 171, SYM_AXIAL, "cylinder"),
    _spec("008_pudding_box", (110, 89, 35), 187, SYM_BOX, "box"),
    _spec("009_gelatin_box", (85, 73, 28), 97, SYM_BOX, "box"),
    _spec("010_potted_meat_can", (97, 50, 82), 370, SYM_BOX, "box"),
    _spec("011_banana", (190, 75, 36), 66, SYM_NONE, "banana"),
    _spec("019_pitcher_base", (190, 130, 235), 178, SYM_NONE, "pitcher"),
    _spec("021_bleach_cleanser", (98, 65, 250), 1131, SYM_NONE, "bottle"),
    _spec("024_bowl", (159, 159, 53), 147, SYM_AXIAL, "bowl"),
    _spec("025_mug", (117, 80, 82), 118, SYM_NONE, "mug"),
    _spec("035_power_drill", (185, 57, 187), 895, SYM_NONE, "drill"),
    _spec("036_wood_block", (85, 85, 200), 729, SYM_SQUARE_BOX, "box"),
    _spec("037_scissors", (87, 200, 14), 82, SYM_NONE, "scissors"),
    _spec("040_large_marker", (18, 18, 121), 16, SYM_AXIAL, "cylinder"),
    _spec("052_extra_large_clamp", (165, 213, 37), 202, SYM_FLIP, "clamp"),
    _spec("061_foam_brick", (75, 50, 50), 28, SYM_BOX, "box"),
)
OBJECTS: Mapping[str, ObjectSpec] = MappingProxyType({s.name: s for s in _CATALOG})
OBJECT_NAMES: tuple[str, ...] = tuple(OBJECTS)


def resolve_name(name: str) -> str:
    """Full YCB name of a catalog object from "025_mug" or "mug"; `UnknownObjectError` otherwise."""
    if name in OBJECTS:
        return name
    for full in OBJECTS:
        if full.split("_", 1)[1] == name:
            return full
    extra = " (it is in DexYCB's id table, id 19, but not among the 20 grasped objects)" \
        if name in ("051_large_clamp", "large_clamp") else ""
    raise UnknownObjectError(f"unknown object {name!r}{extra}; valid names: {', '.join(OBJECT_NAMES)}")


def get_spec(name: str) -> ObjectSpec:
    """Catalog entry of `name` ("025_mug" or "mug")."""
    return OBJECTS[resolve_name(name)]


def name_from_ycb_id(ycb_id: int) -> str:
    """YCB name of a DexYCB id (1..21), e.g. 14 -> "025_mug"."""
    if ycb_id not in DEXYCB_YCB_IDS:
        raise UnknownObjectError(f"unknown DexYCB ycb id {ycb_id!r}; valid ids are 1..21")
    return DEXYCB_YCB_IDS[ycb_id]


# ----------------------------------------------------------------------------------------------- mesh builders
def _finish(mesh: trimesh.Trimesh, name: str) -> trimesh.Trimesh:
    """Merge, orient outwards, centre the bounding box at the origin, and check the mesh is a closed solid."""
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), mesh.faces, process=True)
    mesh.merge_vertices()
    trimesh.repair.fix_winding(mesh)
    if mesh.volume < 0:
        mesh.invert()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise ValidationError(f"procedural mesh of {name!r} is not a closed solid (watertight="
                              f"{mesh.is_watertight}, winding={mesh.is_winding_consistent}, volume={mesh.volume})")
    return mesh


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(parts, engine="manifold")


def _revolve(profile_rz: list[tuple[float, float]], sections: int = 64) -> trimesh.Trimesh:
    """Solid of revolution about z of a (r, z) polyline that starts and ends on the axis (r = 0)."""
    mesh = trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=sections)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _tube(path: np.ndarray, radii: np.ndarray, plane_normal: np.ndarray, sections: int = 24) -> trimesh.Trimesh:
    """Closed tube along a planar path with end caps.

    Args:
        path: (P, 3) centre line [m], lying in a plane with normal `plane_normal`.
        radii: (P,) tube radius at each path point [m].
        plane_normal: (3,) unit normal of the path's plane.
    """
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    e1 = np.broadcast_to(plane_normal, path.shape)
    e2 = np.cross(tangent, e1)
    phi = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    rings = path[:, None, :] + radii[:, None, None] * (
        np.cos(phi)[None, :, None] * e1[:, None, :] + np.sin(phi)[None, :, None] * e2[:, None, :])  # (P, S, 3)
    n_p = len(path)
    verts = np.concatenate([rings.reshape(-1, 3), path[[0, -1]]])
    idx = np.arange(n_p * sections).reshape(n_p, sections)
    a, b = idx[:-1], idx[1:]
    a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    faces = [np.stack([a, b, b1], -1).reshape(-1, 3), np.stack([a, b1, a1], -1).reshape(-1, 3)]
    c0, c1 = n_p * sections, n_p * sections + 1
    faces.append(np.stack([np.full(sections, c0), idx[0], np.roll(idx[0], -1)], -1))
    faces.append(np.stack([np.full(sections, c1), np.roll(idx[-1], -1), idx[-1]], -1))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _box(extents: tuple[float, float, float], centre=(0.0, 0.0, 0.0), yaw: float = 0.0) -> trimesh.Trimesh:
    transform = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    transform[:3, 3] = centre
    return trimesh.creation.box(extents=extents, transform=transform)


def _bar(p0: tuple[float, float], p1: tuple[float, float], width: float, height: float) -> trimesh.Trimesh:
    """Box of the given width and height (z) joining two points of the xy-plane."""
    d = np.subtract(p1, p0)
    centre = (*np.add(p0, p1) / 2, 0.0)
    return _box((float(np.linalg.norm(d)), width, height), centre, float(np.arctan2(d[1], d[0])))


def _handle(x_top: float, x_bottom: float, z_top: float, z_bottom: float, reach: float, radius: float,
            n: int = 40) -> trimesh.Trimesh:
    """C-shaped handle in the xz-plane from (x_top, z_top) out to +x by `reach` and back to (x_bottom, z_bottom)."""
    theta = np.linspace(np.pi / 2, -np.pi / 2, n)
    s = (1 - np.sin(theta)) / 2  # 0 at the top end, 1 at the bottom end
    x = (1 - s) * x_top + s * x_bottom + reach * np.cos(theta)
    z = (z_top + z_bottom) / 2 + (z_top - z_bottom) / 2 * np.sin(theta)
    return _tube(np.stack([x, np.zeros(n), z], 1), np.full(n, radius), np.array([0.0, 1.0, 0.0]))


def _container(outer_rz, inner_rz, handle: trimesh.Trimesh | None) -> trimesh.Trimesh:
    """Open-top vessel: (outer solid [+ handle]) minus the cavity (which reaches above the rim)."""
    body = _revolve(outer_rz)
    if handle is not None:
        body = _union([body, handle])
    return trimesh.boolean.difference([body, _revolve(inner_rz)], engine="manifold")


def _build_cylinder(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=dx / 2, height=dz, sections=64)


def _build_box(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(dx, dy, dz))


def _build_bottle(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    """Revolved bottle (body, shoulder, neck, cap) with an elliptic cross-section dx by dy."""
    r, h = dx / 2, dz
    profile = [(0, 0), (0.9 * r, 0), (r, 0.04 * h), (r, 0.68 * h), (0.75 * r, 0.78 * h), (0.35 * r, 0.84 * h),
               (0.3 * r, 0.86 * h), (0.3 * r, 0.93 * h), (0.12 * r, 0.95 * h), (0.1 * r, h), (0, h)]
    mesh = _revolve(profile)
    mesh.apply_scale([1.0, dy / dx, 1.0])
    return mesh


def _build_bowl(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    r, h, t, r_base = dx / 2, dz, 0.004, 0.35 * dx / 2
    phi = np.linspace(0, np.pi / 2, 24)
    outer = [(0, 0)] + [(r_base + (r - r_base) * np.sin(p), h * (1 - np.cos(p))) for p in phi]
    inner = [(r_base * 0.9 + (r - t - r_base * 0.9) * np.sin(p), t + (h - t) * (1 - np.cos(p))) for p in phi]
    return _revolve(outer + inner[::-1] + [(0, t)])


def _build_mug(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    r, h, t, bottom = dy / 2, dz, 0.003, 0.006
    reach, r_h = dx - dy - 0.006, 0.006
    handle = _handle(r - 2 * t, r - 2 * t, 0.78 * h, 0.22 * h, reach + 2 * t, r_h)
    return _container([(0, 0), (r, 0), (r, h), (0, h)],
                      [(0, bottom), (r - t, bottom), (r - t, h + 0.01), (0, h + 0.01)], handle)


def _build_pitcher(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    r, h, t = dy / 2, dz, 0.004
    rz = [(0.85 * r, 0), (r, 0.3 * h), (0.95 * r, 0.6 * h), (0.82 * r, 0.9 * h), (0.85 * r, h)]
    r_h = 0.009
    z_top, z_bot = 0.82 * h, 0.38 * h

    def wall(z: float) -> float:  # outer radius at height z
        return float(np.interp(z, [p[1] for p in rz], [p[0] for p in rz]))

    reach = dx - r - r_h - (wall(z_top) + wall(z_bot)) / 2 + 2 * t  # handle's outer edge at x = dx - r
    handle = _handle(wall(z_top) - 2 * t, wall(z_bot) - 2 * t, z_top, z_bot, reach, r_h)
    inner = [(0, 0.006)] + [(max(p[0] - t, 0.01), max(p[1], 0.006)) for p in rz] + [(0.85 * r - t, h + 0.01),
                                                                                     (0, h + 0.01)]
    return _container([(0, 0)] + rz + [(0, h)], inner, handle)


def _build_banana(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    """Tapered tube along a circular arc in the xy-plane, thickness dz."""
    r_max, r_end = dz / 2, 0.2 * dz / 2
    chord, sag = dx - 2 * r_end, dy - r_max - r_end
    rc = (chord ** 2 / 4 + sag ** 2) / (2 * sag)
    half = np.arcsin(chord / 2 / rc)
    ang = np.linspace(-half, half, 48)
    path = np.stack([rc * np.sin(ang), rc * np.cos(ang), np.zeros_like(ang)], 1)
    u = np.linspace(0, 1, len(ang))
    radii = r_end + (r_max - r_end) * np.sin(np.pi * u) ** 0.6
    return _tube(path, radii, np.array([0.0, 0.0, 1.0]))


def _build_drill(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    """Motor housing (cylinder along x) + chuck at +x + grip box + battery box at the bottom."""
    r_body, body_len, chuck_len = dy / 2, 0.62 * dx, 0.2 * dx
    x0 = -dx / 2
    z_body = dz / 2 - r_body
    body = trimesh.creation.cylinder(radius=r_body, height=body_len, sections=48,
                                     transform=_axis_x(x0 + body_len / 2, z_body))
    chuck = trimesh.creation.cylinder(radius=0.4 * r_body, height=chuck_len + 0.01, sections=32,
                                      transform=_axis_x(x0 + body_len + chuck_len / 2 - 0.005, z_body))
    tip = trimesh.creation.cylinder(radius=0.12 * r_body, height=dx - body_len - chuck_len + 0.01, sections=16,
                                    transform=_axis_x((x0 + body_len + chuck_len + dx / 2) / 2, z_body))
    grip_h = z_body - (-dz / 2 + 0.035) + 0.01  # from the motor axis into the battery
    grip = _box((0.04, 0.75 * dy, grip_h), (x0 + 0.35 * body_len, 0.0, z_body - grip_h / 2))
    battery = _box((0.5 * dx, dy, 0.035), (x0 + 0.25 * dx + 0.002, 0.0, -dz / 2 + 0.0175))
    return _union([body, chuck, tip, grip, battery])


def _axis_x(x: float, z: float) -> np.ndarray:
    transform = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    transform[:3, 3] = (x, 0.0, z)
    return transform


def _build_scissors(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    """Two crossing blades (thin plates) towards +y, two finger rings (annuli) towards -y, thickness dz."""
    ring_r = 0.23 * dx
    ring_x, ring_y = dx / 2 - ring_r, -dy / 2 + ring_r
    tip_y = dy / 2
    parts = [_bar((0.0, 0.0), (s * 0.004, tip_y), 0.012, 0.4 * dz) for s in (-1, 1)]
    for s in (-1, 1):
        parts.append(trimesh.creation.annulus(0.6 * ring_r, ring_r, dz, sections=40,
                                              transform=trimesh.transformations.translation_matrix(
                                                  (s * ring_x, ring_y, 0.0))))
        parts.append(_bar((0.0, 0.005), (s * ring_x * 0.8, ring_y + 0.8 * ring_r), 0.01, 0.6 * dz))
    parts.append(trimesh.creation.cylinder(radius=0.007, height=0.6 * dz, sections=24))
    return _union(parts)


def _build_clamp(dx: float, dy: float, dz: float) -> trimesh.Trimesh:
    """Spring clamp lying flat: pivot block, two jaws towards +y, two diverging handles towards -y."""
    w = 0.022
    jaw_y, handle_y = dy / 2, -dy / 2 + 0.3 * w
    parts = [_box((0.05, 0.04, dz))]
    for s in (-1, 1):
        parts.append(_bar((s * 0.012, 0.0), (s * 0.02, jaw_y), w, 0.8 * dz))
        parts.append(_bar((s * 0.012, 0.0), (s * (dx / 2 - w / 2), handle_y), w, 0.8 * dz))
    return _union(parts)


_BUILDERS = {"cylinder": _build_cylinder, "box": _build_box, "bottle": _build_bottle, "bowl": _build_bowl,
             "mug": _build_mug, "pitcher": _build_pitcher, "banana": _build_banana, "drill": _build_drill,
             "scissors": _build_scissors, "clamp": _build_clamp}


@functools.lru_cache(maxsize=None)
def _procedural_cached(name: str) -> trimesh.Trimesh:
    spec = OBJECTS[name]
    return _finish(_BUILDERS[spec.shape](*spec.dims_m), name)


def procedural_mesh(name: str) -> trimesh.Trimesh:
    """Watertight stand-in mesh of a catalog object in its canonical frame [m] (a fresh copy; cached build)."""
    return _procedural_cached(resolve_name(name)).copy()


@functools.lru_cache(maxsize=64)
def _load_real_cached(path: str, mtime_ns: int) -> trimesh.Trimesh:
    return read_mesh(path)


def read_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """The triangles of a mesh file [file units] as one `trimesh.Trimesh`: scenes concatenated, geometry only, vertices
    merged. `FormatError` naming the file when it cannot be read or holds no triangles."""
    try:
        mesh = trimesh.load(path, force="mesh", skip_materials=True)
    except Exception as exc:  # trimesh raises many types on a broken file
        raise FormatError(f"{path}: cannot be read as a mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FormatError(f"{path}: holds no triangles")
    # Geometry only: rebuilding without the UVs lets vertices split at texture seams merge, so a closed model
    # comes out watertight.
    return trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), mesh.faces, process=True)


def object_mesh_path(name: str, root: str | os.PathLike) -> Path:
    """DexYCB model path `root/models/<name>/textured_simple.obj`."""
    return Path(root) / "models" / name / "textured_simple.obj"


def load_object(name: str, root: str | os.PathLike | None = None) -> trimesh.Trimesh:
    """Mesh of an object [m]: the real DexYCB mesh when `root/models/<name>/textured_simple.obj` exists (geometry
    only, texture dropped, vertices merged), else the procedural one. Returns a fresh copy each call (builds and
    loads are cached; a real file is re-read when its modification time changes).

    `name` is a catalog name ("025_mug" or "mug"); with a `root`, any name of DexYCB's id table (including
    "051_large_clamp") may be loaded from its real file.
    """
    if root is not None:
        full = name if name in DEXYCB_YCB_IDS.values() else resolve_name(name)
        path = object_mesh_path(full, root)
        if path.is_file():
            return _load_real_cached(str(path.resolve()), path.stat().st_mtime_ns).copy()
        if full not in OBJECTS:
            raise MissingFileError(f"{path} not found and {full!r} has no procedural mesh")
    return procedural_mesh(name)


# ----------------------------------------------------------------------------------------------------- helpers
def _vertices(mesh_or_points) -> np.ndarray:
    pts = np.asarray(mesh_or_points.vertices if isinstance(mesh_or_points, trimesh.Trimesh) else mesh_or_points,
                     dtype=np.float64)
    check_shape("vertices", pts.shape, (None, 3))
    if pts.ndim != 2 or len(pts) == 0:
        raise ValidationError(f"vertices: need a non-empty (V, 3) array, got shape {pts.shape}")
    return pts


def diameter(mesh_or_points) -> float:
    """Largest distance between two vertices [m] (computed on the convex hull); ADD(-S) thresholds use it.

    Args:
        mesh_or_points: a trimesh.Trimesh or (V, 3) points [m].
    """
    pts = _vertices(mesh_or_points)
    if len(pts) >= 4:
        try:
            pts = trimesh.convex.convex_hull(pts).vertices
        except Exception:  # degenerate (planar or collinear) point set: use all points
            pass
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


@dataclass(frozen=True)
class MassProperties:
    """Rigid-body properties of an object mesh with uniform density.

    Attributes:
        mass_kg: mass [kg]. volume_m3: mesh volume [m^3]. density: mass / volume [kg/m^3].
        com: (3,) centre of mass in the object frame [m]. inertia_com: (3, 3) inertia about the com, object axes
        [kg m^2].
    """

    mass_kg: float
    volume_m3: float
    density: float
    com: np.ndarray
    inertia_com: np.ndarray


def mass_properties(spec: ObjectSpec, mesh: trimesh.Trimesh) -> MassProperties:
    """Centre of mass and inertia about it of `mesh` with density = spec.mass_kg / mesh volume."""
    if not mesh.is_watertight:
        raise ValidationError(f"{spec.name}: mass properties need a watertight mesh (this one has holes); "
                              "repair it or use the procedural mesh")
    volume = float(mesh.volume)
    if not volume > 0:
        raise ValidationError(f"{spec.name}: mesh volume is {volume}, expected > 0 (inverted faces?)")
    props = trimesh.triangles.mass_properties(mesh.triangles, density=spec.mass_kg / volume)
    return MassProperties(spec.mass_kg, volume, spec.mass_kg / volume,
                          np.asarray(props["center_mass"], dtype=np.float64),
                          np.asarray(props["inertia"], dtype=np.float64))


def sample_surface_points(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points [m] uniform over the surface area; the same (mesh, n, seed) always gives the same points."""
    if n <= 0:
        raise ValidationError(f"sample_surface_points: n must be > 0, got {n}")
    rng = np.random.default_rng(seed)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    tri = np.asarray(mesh.triangles, dtype=np.float64)[face]  # (n, 3, 3)
    return tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])


def keypoints(mesh: trimesh.Trimesh) -> np.ndarray:
    """(9, 3) [m]: the 8 corners of the axis-aligned bounding box, corner i taking max on axis a when bit
    (2 - a) of i is set (i = 0 is (xmin, ymin, zmin), i = 7 (xmax, ymax, zmax)), then the box centre."""
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    corners = np.array([[(hi if b else lo)[a] for a, b in enumerate(bits)]
                        for bits in itertools.product((0, 1), repeat=3)])
    return np.concatenate([corners, ((lo + hi) / 2)[None]])


def write_obj(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write `mesh` as a Wavefront OBJ (v and f lines, 1-based), creating parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# dhoi-bench procedural object mesh, metres"]
    lines += [f"v {x:.8f} {y:.8f} {z:.8f}" for x, y, z in np.asarray(mesh.vertices, dtype=np.float64)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_dexycb_models(root: str | os.PathLike, names: tuple[str, ...] = OBJECT_NAMES) -> list[Path]:
    """Write the procedural meshes as `root/models/<name>/textured_simple.obj` (DexYCB layout)."""
    return [write_obj(procedural_mesh(n), object_mesh_path(resolve_name(n), root)) for n in names]
