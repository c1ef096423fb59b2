"""Host-side image/video helpers for reports: tiling views, upscaling, labels, candidate grids,
PNG and video files. NumPy in, NumPy out (JAX arrays are accepted and copied to the host).

Images are ``uint8[h, w, 3]``; stacks keep leading axes (``[..., h, w, 3]``).
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence

import imageio.v3 as iio
import numpy as np
from jaxtyping import UInt8
from PIL import Image, ImageDraw, ImageFont

_HIGHLIGHT = (40, 220, 60)
_BORDER = (40, 40, 40)


def _as_images(name: str, x, min_ndim: int = 3) -> np.ndarray:
    """``x`` as a uint8 array [..., h, w, 3]; clear errors otherwise."""
    arr = np.asarray(x)
    if arr.dtype != np.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {arr.dtype}")
    if arr.ndim < min_ndim or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape [..., h, w, 3] with >= {min_ndim} dims, got {arr.shape}")
    return arr


def _color(name: str, c) -> tuple[int, int, int]:
    arr = np.asarray(c)
    if arr.shape != (3,) or np.any(arr < 0) or np.any(arr > 255):
        raise ValueError(f"{name}: expected 3 ints in [0, 255], got {c!r}")
    return tuple(int(v) for v in arr)


def tile_views(images: UInt8[np.ndarray, "... V h w 3"]) -> UInt8[np.ndarray, "... h Vw 3"]:
    """Views side by side, left to right in view order: [..., V, h, w, 3] -> [..., h, V*w, 3]."""
    arr = _as_images("images", images, min_ndim=4)
    v, h, w = arr.shape[-4:-1]
    lead = arr.shape[:-4]
    return np.moveaxis(arr, -4, -3).reshape(*lead, h, v * w, 3)


def upscale(img: UInt8[np.ndarray, "... h w 3"], k: int) -> UInt8[np.ndarray, "... kh kw 3"]:
    """Nearest-neighbour upscaling by an integer factor ``k >= 1``."""
    arr = _as_images("img", img)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k: expected an int >= 1, got {k!r}")
    return np.repeat(np.repeat(arr, k, axis=-3), k, axis=-2)


def write_png(path: str | os.PathLike, img: UInt8[np.ndarray, "h w 3"]) -> str:
    """Write one image as PNG (parent folders created); returns the path."""
    arr = _as_images("img", img)
    if arr.ndim != 3:
        raise ValueError(f"img: expected shape [h, w, 3], got {arr.shape}")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    Image.fromarray(arr).save(path, format="PNG")
    return path


def have_ffmpeg() -> bool:
    """Whether mp4 writing is available (imageio-ffmpeg installed)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def write_video(path: str | os.PathLike, frames: UInt8[np.ndarray, "T h w 3"], fps: float = 10.0) -> str:
    """Write frames as H.264 mp4 if ``path`` ends in .mp4 and imageio-ffmpeg is installed, else as
    a looping GIF next to it (suffix replaced by .gif). Returns the path actually written.

    Odd sizes are padded by one edge row/column for the mp4 encoder. GIF writers merge
    identical consecutive frames, so a GIF read back may hold fewer frames than were written.
    """
    arr = _as_images("frames", frames, min_ndim=4)
    if arr.ndim != 4 or arr.shape[0] < 1:
        raise ValueError(f"frames: expected shape [T>=1, h, w, 3], got {arr.shape}")
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"fps: expected a number > 0, got {fps!r}")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    root, ext = os.path.splitext(path)
    if ext.lower() == ".mp4" and have_ffmpeg():
        pad_h, pad_w = arr.shape[1] % 2, arr.shape[2] % 2
        arr = np.pad(arr, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
        iio.imwrite(path, arr, extension=".mp4", plugin="FFMPEG", fps=fps, macro_block_size=1)
        return path
    path = root + ".gif"
    iio.imwrite(path, arr, extension=".gif", plugin="pillow", duration=1000.0 / fps, loop=0)
    return path


def _font(size: int | None):
    """Pillow's crisp bitmap font (about 6x11 px) for ``None``, else its scalable default font."""
    if size is None:
        return ImageFont.load_default_imagefont()
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"size: expected None or an int >= 1, got {size!r}")
    return ImageFont.load_default(size=size)


def label(
    img: UInt8[np.ndarray, "h w 3"],
    text: str,
    xy: tuple[int, int] = (1, 1),
    color: Sequence[int] = (255, 255, 255),
    background: Sequence[int] | None = (0, 0, 0),
    size: int | None = None,
) -> UInt8[np.ndarray, "h w 3"]:
    """A copy of ``img`` with ``text`` drawn at ``xy`` = (x, y) pixels from the top left, on a
    filled box of ``background`` (None: no box). For scores on small imagined frames: the
    default bitmap font is about 6x11 px; ``size`` picks an antialiased font of that height."""
    arr = _as_images("img", img)
    if arr.ndim != 3:
        raise ValueError(f"img: expected shape [h, w, 3], got {arr.shape}")
    if not isinstance(text, str):
        raise TypeError(f"text: expected str, got {type(text).__name__}")
    pil = Image.fromarray(arr.copy())
    draw = ImageDraw.Draw(pil)
    font = _font(size)
    if background is not None:
        left, top, right, bottom = draw.textbbox(xy, text, font=font)
        draw.rectangle((left - 1, top - 1, right, bottom), fill=_color("background", background))
    draw.text(xy, text, fill=_color("color", color), font=font)
    return np.asarray(pil)


def grid(
    frames: UInt8[np.ndarray, "C h w 3"],
    ncols: int,
    highlight: int | None = None,
    border: int = 2,
    highlight_color: Sequence[int] = _HIGHLIGHT,
) -> UInt8[np.ndarray, "H W 3"]:
    """Frames in a grid (row-major, ``ncols`` per row, empty cells black), each framed by a
    ``border``-pixel dark edge; the frame at index ``highlight`` gets a coloured edge instead.
    Output: [rows*(h+2b), ncols*(w+2b), 3]."""
    arr = _as_images("frames", frames, min_ndim=4)
    if arr.ndim != 4 or arr.shape[0] < 1:
        raise ValueError(f"frames: expected shape [C>=1, h, w, 3], got {arr.shape}")
    c, h, w, _ = arr.shape
    if not isinstance(ncols, (int, np.integer)) or ncols < 1:
        raise ValueError(f"ncols: expected an int >= 1, got {ncols!r}")
    if not isinstance(border, (int, np.integer)) or border < 0:
        raise ValueError(f"border: expected an int >= 0, got {border!r}")
    if highlight is not None:
        highlight = int(np.asarray(highlight))  # accepts a 0-d (JAX) array, e.g. StepOut.chosen
        if not 0 <= highlight < c:
            raise ValueError(f"highlight: expected an index in [0, {c}), got {highlight}")
    rows = -(-c // ncols)
    cell_h, cell_w = h + 2 * border, w + 2 * border
    out = np.zeros((rows * cell_h, ncols * cell_w, 3), np.uint8)
    for i in range(c):
        r, q = divmod(i, ncols)
        edge = _color("highlight_color", highlight_color) if i == highlight else _BORDER
        cell = out[r * cell_h : (r + 1) * cell_h, q * cell_w : (q + 1) * cell_w]
        cell[:] = edge
        cell[border : border + h, border : border + w] = arr[i]
    return out
