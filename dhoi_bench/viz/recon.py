"""`dhoi-bench viz recon`: one clip's camera frames with every source's hand and object meshes overlaid.

Glossary: T frames of the clip, S sources (one panel each), V = 778 MANO vertices, J = 21 joints, H x W panel [px].

Sources (`resolve_sources`): `gt` is the dataset's ground truth (the clip's labels, `HOIClip.trajectory`); any
other name is the trajectory source `RECON_DIR/<name>` (`dhoi-bench reconstruct` writes
runs/reconstruct/{input,smoothing,dynamichoi}), unless `--source-dirs` names the directories: one per non-gt
entry of `--sources`, in the same order (the names stay the panel captions). A source must hold the clip as
`<clip_id>.npz`, a camera-frame trajectory with the clip's number of frames.

Panel: the clip's colour image resized to width W (intrinsics scaled alike: f' = s f, c' = s (c + 1/2) - 1/2,
pixel centres at integers as in `core/world/render.py`), the source's hand (orange) and object (blue) rendered
by the numpy z-buffer in the clip's camera frame and alpha-blended (alpha `ALPHA`) over the pixels they cover,
and a caption: the source's name, the frame index, and at that frame its MPJPE (root-relative, against GT, as
`evaluate`'s mpjpe_mm) and its hand-object offset error |(w - t) - (w* - t*)| (wrist w relative to the object
translation t, against GT, as ho_offset_mm), both [mm]. A video frame (or a PNG row) is the S panels side by
side, (H, S W, 3); a PNG stacks one row per chosen frame.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dhoi_bench.configs import VizReconConfig
from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.trajectory import HOITrajectory
from dhoi_bench.viz.output import check_out, draw_caption, panel_row, write_mp4, write_png

GT = "gt"
HAND_LABEL, OBJECT_LABEL = 1, 2  # labels of the rendered overlay's segmentation
HAND_COLOR = (0.95, 0.62, 0.30)
OBJECT_COLOR = (0.30, 0.62, 0.95)
ALPHA = 0.6
PNG_FRAMES = 4  # frames of a PNG strip when --frames is not given (evenly spaced)


def clip_ids(ds) -> list[str]:
    """Ids of every clip of a `DexYCB` (its clip keys joined as `HOIClip.clip_id` is: subject_sequence_serial)."""
    return ["_".join(key) for key in ds.clip_keys]


def find_clip(root: Path, clip_id: str):
    """The `HOIClip` `clip_id` of the DexYCB-layout dataset at `root` (any split); ValidationError listing some."""
    from dhoi_bench.core.data.dexycb import DexYCB

    ds = DexYCB(root, split="s0", subset="all")
    ids = clip_ids(ds)
    if clip_id not in ids:
        raise ValidationError(f"--clip {clip_id!r}: no such clip in {root} ({len(ids)} clips, e.g. "
                              f"{', '.join(ids[:3])})")
    return ds[ids.index(clip_id)]


def resolve_sources(names: Sequence[str], source_dirs: Sequence[Path] | None,
                    recon_dir: Path) -> list[tuple[str, Path | None]]:
    """(name, directory or None for gt) of every panel (module docstring)."""
    if not names:
        raise ValidationError("--sources: give at least one source name")
    named = [n for n in names if n != GT]
    if source_dirs is not None and len(source_dirs) != len(named):
        raise ValidationError(f"--source-dirs: got {len(source_dirs)} directories for the {len(named)} non-gt "
                              f"sources {named}; give one per non-gt name of --sources, in order")
    dirs = iter(source_dirs if source_dirs is not None else [Path(recon_dir) / n for n in named])
    return [(n, None if n == GT else Path(next(dirs))) for n in names]


def load_source_clip(name: str, path: Path, clip) -> HOITrajectory:
    """Clip `clip.clip_id` of the trajectory source at `path`, checked against the clip."""
    from dhoi_bench.core.trajectory import load_source

    if not path.is_dir():
        raise MissingFileError(f"source {name!r}: directory {path} not found; `dhoi-bench reconstruct` writes "
                               "runs/reconstruct/{input,smoothing,dynamichoi}, or name directories with --source-dirs")
    src = load_source(path)
    if not (path / f"{clip.clip_id}.npz").is_file():
        ids = src.clip_ids
        raise MissingFileError(f"source {name!r} ({path}) has no clip {clip.clip_id} ({len(ids)} clips"
                               f"{', e.g. ' + ', '.join(ids[:3]) if ids else ''}); `reconstruct` covers the val "
                               "and test clips")
    traj = src.load(clip.clip_id)
    if traj.frame != "camera" or traj.num_frames != clip.num_frames:
        raise FormatError(f"source {name!r}: {path / clip.clip_id}.npz is a {traj.frame}-frame clip of "
                          f"{traj.num_frames} frames; the overlay needs the camera frame and {clip.num_frames} frames")
    return traj


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K (3, 3) of an image resized by (sx, sy), pixel centres at integer coordinates."""
    S = np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]])
    return S @ K


@dataclass(frozen=True)
class Panel:
    """One source at one frame: rgb (H, W, 3) uint8 with caption; seg (H, W) uint8 of the overlay
    (0 none, `HAND_LABEL`, `OBJECT_LABEL`); caption the text drawn."""

    rgb: np.ndarray
    seg: np.ndarray
    caption: str


@dataclass(frozen=True)
class _Source:
    name: str
    traj: HOITrajectory
    verts: np.ndarray      # (T, V, 3) [m] camera frame
    faces: np.ndarray      # (F, 3)
    mpjpe_mm: np.ndarray   # (T,)
    ho_mm: np.ndarray      # (T,)


class ReconViz:
    """One clip and its sources, prepared for rendering (MANO vertices and per-frame errors of every source).

    Args:
        clip: a `HOIClip` (its images, camera and ground truth).
        sources: (name, camera-frame trajectory with the clip's frames) per panel, in order.
        width: panel width W [px]; the height keeps the image's aspect, rounded to an even number.
    """

    def __init__(self, clip, sources: Sequence[tuple[str, HOITrajectory]], width: int = 320) -> None:
        from dhoi_bench.core.eval import metrics as M
        from dhoi_bench.core.eval.evaluate import hand_outputs
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano

        self.clip = clip
        self.width = int(width)
        self.height = max(2, 2 * int(round(clip.height * self.width / clip.width / 2)))
        self.K = scale_intrinsics(clip.trajectory.K, self.width / clip.width, self.height / clip.height)
        layers = {side: ManoLayer(load_mano(None, side=side)).double() for side in ("right", "left")}
        gt = clip.trajectory
        jg, _ = hand_outputs(layers[gt.side], gt)                                 # (T, J, 3)
        mesh = clip.object_mesh()
        self._obj_v = np.asarray(mesh.vertices, dtype=np.float64)
        self._obj_f = np.asarray(mesh.faces, dtype=np.int64)
        self.sources: list[_Source] = []
        for name, traj in sources:
            j, v = hand_outputs(layers[traj.side], traj)
            self.sources.append(_Source(
                name, traj, v, layers[traj.side].faces.numpy(), 1e3 * M.mpjpe_per_frame(j, jg, root_index=0),
                1e3 * M.hand_object_offset_error_per_frame(j[:, 0], traj.obj_trans, jg[:, 0], gt.obj_trans)))

    def image(self, f: int) -> np.ndarray:
        """(H, W, 3) uint8 colour image of frame f, resized to the panel size."""
        from PIL import Image

        rgb = self.clip.frame(f)
        if rgb.shape[:2] != (self.height, self.width):
            rgb = np.asarray(Image.fromarray(rgb).resize((self.width, self.height), Image.BILINEAR))
        return rgb

    def caption(self, s: _Source, f: int) -> str:
        if s.name == GT:
            return f"gt  f{f}  (reference)"
        return f"{s.name}  f{f}  MPJPE {s.mpjpe_mm[f]:.1f}  HO {s.ho_mm[f]:.1f} mm"

    def panels(self, f: int) -> list[Panel]:
        """The S panels of frame f."""
        from dhoi_bench.core.world.render import RenderMesh, render_frame

        if not 0 <= f < self.clip.num_frames:
            raise ValidationError(f"frame {f} out of range [0, {self.clip.num_frames})")
        image = self.image(f).astype(np.float32)
        out = []
        for s in self.sources:
            R, t = s.traj.obj_rotmat[f], s.traj.obj_trans[f]
            meshes = [RenderMesh(s.verts[f], s.faces, np.array(HAND_COLOR), HAND_LABEL),
                      RenderMesh(self._obj_v @ R.T + t, self._obj_f, np.array(OBJECT_COLOR), OBJECT_LABEL)]
            rgb, seg, _ = render_frame(meshes, self.K, np.eye(4), self.width, self.height)
            mask = (seg > 0)[..., None]
            blended = np.where(mask, ALPHA * rgb + (1.0 - ALPHA) * image, image)
            text = self.caption(s, f)
            out.append(Panel(draw_caption(np.round(blended).astype(np.uint8), text), seg, text))
        return out

    def frame(self, f: int) -> np.ndarray:
        """(H, S W, 3) uint8: the panels of frame f side by side."""
        return panel_row([p.rgb for p in self.panels(f)])


def select_frames(frames: Sequence[int] | None, num_frames: int, suffix: str) -> list[int]:
    """The frames to draw: `frames` (checked), else every frame (mp4) or `PNG_FRAMES` evenly spaced ones (png)."""
    if frames is None:
        if suffix == ".mp4":
            return list(range(num_frames))
        return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, min(PNG_FRAMES, num_frames))})
    bad = [f for f in frames if not 0 <= f < num_frames]
    if bad:
        raise ValidationError(f"--frames: {bad[0]} is out of range; the clip has {num_frames} frames "
                              f"(0..{num_frames - 1})")
    return list(frames)


def viz_recon(cfg: VizReconConfig) -> dict:
    """Write the overlay video / strip of `cfg` (module docstring).

    Returns:
        {"out": path, "frames": N, "panels": S, "width": W, "height": H, "seconds": wall time of rendering and
        writing [s]}.
    """
    from tqdm import tqdm

    suffix = check_out(cfg.out, (".mp4", ".png"))
    clip = find_clip(cfg.root, cfg.clip)
    sources = [(name, clip.trajectory if path is None else load_source_clip(name, path, clip))
               for name, path in resolve_sources(cfg.sources, cfg.source_dirs, cfg.recon_dir)]
    frames = select_frames(cfg.frames, clip.num_frames, suffix)
    viz = ReconViz(clip, sources, cfg.width)
    t0 = time.perf_counter()
    rows = (viz.frame(f) for f in tqdm(frames, desc="viz recon", unit="frame", disable=not cfg.progress))
    if suffix == ".png":
        write_png(cfg.out, np.concatenate(list(rows), axis=0))
    else:
        write_mp4(cfg.out, rows, fps=clip.trajectory.fps)
    return {"out": Path(cfg.out), "frames": len(frames), "panels": len(sources), "width": viz.width,
            "height": viz.height, "seconds": time.perf_counter() - t0}
