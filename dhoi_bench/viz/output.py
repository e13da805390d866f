"""Output of the visualisations: checking `--out`, captions, panel rows, and writing mp4 videos or PNG images.

Glossary: H x W panel [px], S panels side by side, N frames.

Every panel row is (H, S W, 3) uint8. mp4 files are H.264 (yuv420p) through imageio-ffmpeg, which needs even
sizes: a row with an odd height or width is padded by one black row / column at the bottom / right. Files are
written to a temporary name in the destination directory and renamed, so a failed write leaves nothing behind.
"""
from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from dhoi_bench.core.errors import ShapeError, ValidationError

CAPTION_HEIGHT = 14  # [px] the caption strip at the top of a panel


def check_out(out: Path, suffixes: Sequence[str]) -> str:
    """Check that `out` can be written as one of `suffixes` (e.g. (".mp4", ".png")); create its directory.

    Returns:
        the suffix, lower case.
    Raises:
        ValidationError: another suffix, `out` is a directory, or its directory cannot be created or written.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in suffixes:
        raise ValidationError(f"--out {out}: suffix {out.suffix or '(none)'!r} not supported; name a "
                              f"{' or '.join(suffixes)} file")
    if out.is_dir():
        raise ValidationError(f"--out {out}: is a directory; name a {suffix} file")
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValidationError(f"--out {out}: cannot create its directory {parent} ({exc.strerror or exc}); "
                              "choose a location you can write to") from exc
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValidationError(f"--out {out}: directory {parent} is not writable; choose a location you can write to")
    return suffix


def draw_caption(rgb: np.ndarray, text: str) -> np.ndarray:
    """A copy of panel `rgb` (H, W, 3) uint8 with `text` in white on a dark strip along its top edge."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(rgb))
    strip = np.asarray(img, dtype=np.float32).copy()
    strip[:CAPTION_HEIGHT] *= 0.35
    img = Image.fromarray(strip.astype(np.uint8))
    ImageDraw.Draw(img).text((3, 1), text, fill=(255, 255, 255), font=_font())
    return np.asarray(img)


def _font():
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=11)
    except (TypeError, OSError, ImportError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def panel_row(panels: Sequence[np.ndarray]) -> np.ndarray:
    """Panels (H, W_i, 3) uint8 side by side -> (H, sum W_i, 3)."""
    if not panels:
        raise ValidationError("panel_row: no panels")
    heights = {p.shape[0] for p in panels}
    if len(heights) != 1 or any(p.ndim != 3 or p.shape[2] != 3 for p in panels):
        raise ShapeError(f"panel_row: got panel shapes {[p.shape for p in panels]}, expected (H, W, 3) with one H")
    return np.concatenate(panels, axis=1)


def _even(frame: np.ndarray) -> np.ndarray:
    H, W = frame.shape[:2]
    if H % 2 == 0 and W % 2 == 0:
        return frame
    return np.pad(frame, ((0, H % 2), (0, W % 2), (0, 0)))


def write_mp4(out: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write (H, W, 3) uint8 frames as an H.264 mp4 at `fps` [Hz]; returns the number of frames written."""
    import imageio.v2 as imageio

    out = Path(out)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.mp4")
    n = 0
    try:
        with imageio.get_writer(tmp, fps=float(fps), format="FFMPEG", codec="libx264", pixelformat="yuv420p",
                                macro_block_size=1, quality=8) as writer:  # type: ignore[arg-type]
            for frame in frames:
                writer.append_data(_even(np.asarray(frame, dtype=np.uint8)))
                n += 1
        if n == 0:
            raise ValidationError(f"--out {out}: no frames to write")
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return n


def write_png(out: Path, image: np.ndarray) -> None:
    """Write one (H, W, 3) uint8 image as an optimised PNG."""
    from PIL import Image

    out = Path(out)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.png")
    try:
        Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(tmp, format="PNG", optimize=True)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
