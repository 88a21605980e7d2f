"""Writing rendered frames to files: PNG, GIF, and MP4 (with the optional imageio-ffmpeg)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def save_png(image, path) -> Path:
    """Write an (H, W, 3) uint8 image as PNG; returns the path."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(image, np.uint8)).save(path)
    return path


def save_figure(fig, path, title: str | None = None) -> Path:
    """Lay out a matplotlib ``Figure`` (with ``title`` as its suptitle, when given) and write it
    to ``path`` (PNG by its suffix), creating the folder."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def save_gif(frames: Sequence[np.ndarray], path, fps: float = 10.0) -> Path:
    """Write frames (each (H, W, 3) uint8) as a looping GIF at ``fps`` frames per second.

    GIF stores durations in hundredths of a second (fps is rounded to that) and Pillow merges a
    frame identical to the one before into it, so a still scene gives fewer frames.
    """
    from PIL import Image

    if not len(frames):
        raise ValueError("save_gif needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, np.uint8)).quantize(
        colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) for f in frames]
    duration = max(20, int(round(100.0 / fps)) * 10)
    images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0,
                   optimize=False, disposal=1)
    return path


def mp4_available() -> bool:
    """Whether :func:`save_mp4` can run (imageio with the imageio-ffmpeg plugin installed)."""
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def save_mp4(frames: Sequence[np.ndarray], path, fps: float = 10.0) -> Path:
    """Write frames as an H.264 MP4; needs the optional ``imageio`` and ``imageio-ffmpeg``."""
    if not mp4_available():
        raise RuntimeError("MP4 output needs `pip install imageio imageio-ffmpeg`; "
                           "save_gif works without them")
    import imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f, np.uint8) for f in frames], fps=fps,
                    macro_block_size=1)
    return path


def save_animation(frames: Sequence[np.ndarray], path, fps: float = 10.0) -> Path:
    """GIF or MP4 by the file suffix (``.gif`` / ``.mp4``)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        return save_gif(frames, path, fps)
    if suffix == ".mp4":
        return save_mp4(frames, path, fps)
    raise ValueError(f"animation path must end in .gif or .mp4, got {path!r}")
