"""Clips: frames laid out in panels with captions, written as MP4 (H.264) and a small GIF.

A clip is a list of frames; a frame is one row of panels (grids wrap), each a picture with a
caption strip above it, under a header line for the whole clip. Writing goes through imageio's
ffmpeg plugin (imageio-ffmpeg ships its own ffmpeg binary) into a temporary sibling that is
renamed into place when complete, so an interrupted render leaves no half-written video.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CAPTION_H = 16
HEADER_H = 18
BORDER = 3
MACRO_BLOCK = 16  # H.264 (yuv420p) wants even sizes; 16 avoids ffmpeg's rescaling
WINDOW_COLOUR = (255, 140, 0)
BACKGROUND = (255, 255, 255)
GIF_SCALE = 2  # the GIF: every second frame at half size
GIF_STRIDE = 2


@dataclass(frozen=True)
class Panel:
    image: np.ndarray  # (h, w, 3) uint8
    caption: str
    highlight: bool = False  # the intervention window is open: framed in WINDOW_COLOUR


def grid_columns(n_panels: int) -> int:
    """Columns of a near-square grid: 4 panels as 2 x 2, 6 as 3 x 2."""
    return max(1, math.ceil(math.sqrt(n_panels)))


def _font():
    from PIL import ImageFont

    return ImageFont.load_default()


def compose(panels: list[Panel], header: str, columns: int | None = None) -> np.ndarray:
    """One video frame: the header line, then the panels in a grid (captions above each)."""
    from PIL import Image, ImageDraw

    n = len(panels)
    cols = columns or grid_columns(n)
    rows = -(-n // cols)
    h, w = panels[0].image.shape[:2]
    cell_h, cell_w = h + CAPTION_H + 2 * BORDER, w + 2 * BORDER
    height, width = HEADER_H + rows * cell_h, cols * cell_w
    height += (-height) % MACRO_BLOCK
    width += (-width) % MACRO_BLOCK
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    font = _font()
    draw.text((4, 3), header, fill=(0, 0, 0), font=font)
    for i, panel in enumerate(panels):
        top, left = HEADER_H + (i // cols) * cell_h, (i % cols) * cell_w
        draw.text((left + BORDER + 2, top + 2), panel.caption, fill=(0, 0, 0), font=font)
        if panel.highlight:
            draw.rectangle((left, top + CAPTION_H, left + cell_w - 1, top + cell_h - 1), fill=WINDOW_COLOUR)
        canvas.paste(Image.fromarray(panel.image), (left + BORDER, top + CAPTION_H + BORDER))
    return np.asarray(canvas)


def panel_box(index: int, n_panels: int, shape: tuple[int, int], columns: int | None = None) -> tuple[slice, slice]:
    """Where compose puts panel `index`'s picture (rows, columns) in the frame: tests compare panels."""
    cols = columns or grid_columns(n_panels)
    h, w = shape
    top = HEADER_H + (index // cols) * (h + CAPTION_H + 2 * BORDER) + CAPTION_H + BORDER
    left = (index % cols) * (w + 2 * BORDER) + BORDER
    return slice(top, top + h), slice(left, left + w)


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def write_mp4(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """H.264 MP4 of the frames (all one size), atomically."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=6,
                                pixelformat="yuv420p", macro_block_size=MACRO_BLOCK,
                                ffmpeg_log_level="error") as writer:
            for frame in frames:
                writer.append_data(frame)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _gif_image(frame: np.ndarray):
    from PIL import Image

    return Image.fromarray(frame).resize((frame.shape[1] // GIF_SCALE, frame.shape[0] // GIF_SCALE),
                                         Image.Resampling.BOX)


def write_gif(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """A small looping GIF: every GIF_STRIDE-th frame at 1/GIF_SCALE size, atomically."""
    picked = frames[::GIF_STRIDE] + ([frames[-1]] if (len(frames) - 1) % GIF_STRIDE else [])
    return _save_gif([_gif_image(f) for f in picked], path, fps)


def _save_gif(images: list, path: Path, fps: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=int(round(1000 * GIF_STRIDE / fps)), optimize=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


MAX_GIF_BYTES = 512 * 2**20  # the GIF's frames, held until it is written (PIL writes a GIF whole)


class VideoWriter:
    """The MP4 of frames handed over one at a time (each goes to the encoder as it comes; no frame list is
    kept) and the GIF of the same frames as `write_gif` makes it, whose smaller frames are held, up to
    MAX_GIF_BYTES; both written atomically on `close`, neither on an error."""

    def __init__(self, mp4: Path, fps: int, n_frames: int, gif: Path | None = None):
        import imageio.v2 as imageio

        self.mp4, self.gif, self.fps, self.n_frames = mp4, gif, fps, n_frames
        mp4.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = _temporary(mp4)
        self.writer = imageio.get_writer(self.tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=6,
                                         pixelformat="yuv420p", macro_block_size=MACRO_BLOCK,
                                         ffmpeg_log_level="error")
        self.count, self.picked, self.last = 0, [], None

    def append(self, frame: np.ndarray) -> None:
        if self.gif is not None:
            if self.count == 0:
                self._check_gif_size(frame)
            if self.count % GIF_STRIDE == 0:
                self.picked.append(_gif_image(frame))
            self.last = frame
        self.writer.append_data(frame)
        self.count += 1

    def _check_gif_size(self, frame: np.ndarray) -> None:
        from slfm_cli.core.config import ConfigError

        held = (self.n_frames // GIF_STRIDE + 2) * frame.nbytes // GIF_SCALE**2
        if held > MAX_GIF_BYTES:
            raise ConfigError(f"the GIF of {self.n_frames} frames of {frame.shape[1]}x{frame.shape[0]} would hold "
                              f"{held / 2**20:.0f} MiB of frames, over the limit of {MAX_GIF_BYTES // 2**20} MiB: "
                              "render with --no-gif, a smaller --width/--height, or fewer states per video")

    def close(self) -> None:
        self.writer.close()
        os.replace(self.tmp, self.mp4)
        if self.gif is not None and self.count:
            tail = [_gif_image(self.last)] if (self.count - 1) % GIF_STRIDE else []
            _save_gif(self.picked + tail, self.gif, self.fps)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        try:
            if kind is None:
                self.close()
            else:
                self.writer.close()
        finally:
            self.tmp.unlink(missing_ok=True)
            self.picked = []


def write_poster(frame: np.ndarray, path: Path) -> Path:
    """The PNG a report shows for a video."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        Image.fromarray(frame).save(tmp, format="PNG")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_mp4(path: Path) -> list[np.ndarray]:
    """The decoded frames of an MP4 (tests and the benchmark check what was written)."""
    import imageio.v2 as imageio

    with imageio.get_reader(path, format="FFMPEG") as reader:
        return [np.asarray(f) for f in reader]
