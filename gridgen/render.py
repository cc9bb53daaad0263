"""Pictures of shards: one frame as PNG, a whole drive as GIF or MP4 (forward up, boxes drawn)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from gridgen.dst import pignistic
from gridgen.errors import GridgenError
from gridgen.shards import Shard, dequantize_masses

MOVING_COLOUR = (220, 40, 40)
STATIC_COLOUR = (240, 160, 30)
EGO_COLOUR = (30, 110, 230)


def frame_image(masses: np.ndarray, boxes: np.ndarray, resolution_m: float, scale: int = 4) -> Image.Image:
    """RGB picture of one frame: free white, occupied black, unknown grey; x forward is up, y left is left."""
    m = dequantize_masses(masses)
    p = pignistic(m[..., 0, :, :], m[..., 1, :, :])
    grey = np.rint((1.0 - p) * 255.0).astype(np.uint8)[::-1, ::-1]
    size = grey.shape[0]
    image = Image.fromarray(grey, mode="L").convert("RGB").resize((size * scale, size * scale), Image.NEAREST)
    draw = ImageDraw.Draw(image)
    for box in boxes:
        corners = _box_corners(box) / resolution_m + size / 2
        pixels = [((size - y) * scale, (size - x) * scale) for x, y in corners]
        draw.polygon(pixels, outline=MOVING_COLOUR if box["moving"] else STATIC_COLOUR, width=2)
    c = size * scale / 2
    draw.ellipse((c - 3, c - 3, c + 3, c + 3), fill=EGO_COLOUR)
    return image


def _box_corners(box: np.void) -> np.ndarray:
    """The four ground-plane corners (x, y) of a grid-frame box, in metres."""
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    half_l, half_w = box["length"] / 2, box["width"] / 2
    local = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([box["x"], box["y"]])


def _frame_boxes(boxes: np.ndarray, k: int) -> np.ndarray:
    """The rows of a shard's box table that belong to frame ``k``."""
    return boxes[boxes["frame"] == k] if len(boxes) else boxes


def render_frame(shard_path: str | Path, out: str | Path, frame: int = -1, scale: int = 4) -> Path:
    """Write frame ``frame`` (negative counts from the end) of a shard as a PNG."""
    with Shard(shard_path) as shard:
        n = len(shard)
        k = frame + n if frame < 0 else frame
        if not 0 <= k < n:
            raise GridgenError(f"{shard_path}: frame {frame} is out of range (the shard has {n} frames)")
        image = frame_image(
            shard.masses(k, k + 1)[0], _frame_boxes(shard.boxes, k), shard.config.grid.resolution_m, scale
        )
    out = _output(out, "--render", (".png",))
    try:
        image.save(out, format="PNG")
    except OSError as exc:
        raise GridgenError(f"--render {out}: cannot write the picture: {exc.strerror or exc}") from None
    return out


def _output(out: str | Path, option: str, suffixes: tuple[str, ...]) -> Path:
    """An output path for a picture: not a directory, its folder created (one-line errors otherwise)."""
    out = Path(out)
    if out.is_dir():
        ending = " or ".join(suffixes)
        raise GridgenError(f"{option} {out}: is a directory; give a file name ending in {ending}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GridgenError(f"{option} {out}: cannot create its folder: {exc.strerror or exc}") from None
    return out


def render_animation(shard_path: str | Path, out: str | Path, fps: float = 10.0, scale: int = 2) -> Path:
    """Write every frame of a shard as an animated GIF, or MP4 (needs the ``video`` extra)."""
    out = _output(out, "--animate", (".gif", ".mp4"))
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise GridgenError(f"--animate {out}: animations are written as .gif or .mp4")
    with Shard(shard_path) as shard:
        res = shard.config.grid.resolution_m
        boxes = shard.boxes  # read once, not once per frame
        frames = (
            frame_image(shard.masses(k, k + 1)[0], _frame_boxes(boxes, k), res, scale)
            for k in range(len(shard))
        )
        try:
            if suffix == ".gif":
                first = next(frames, None)
                if first is None:
                    raise GridgenError(f"{shard_path}: the shard has no frames to animate")
                first.save(out, save_all=True, append_images=list(frames), duration=int(1000 / fps), loop=0)
            else:
                _write_mp4(frames, out, fps)
        except PermissionError as exc:
            raise GridgenError(f"--animate {out}: cannot write: {exc.strerror or exc}") from None
    return out


def _write_mp4(frames, out: Path, fps: float) -> None:
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise GridgenError("MP4 output needs imageio and imageio-ffmpeg: pip install -e '.[video]'") from None
    try:
        writer = imageio.get_writer(out, fps=fps, codec="libx264", macro_block_size=1)
    except (ImportError, ValueError, RuntimeError) as exc:
        raise GridgenError(f"MP4 output needs imageio-ffmpeg: pip install -e '.[video]' ({exc})") from None
    with writer:
        for image in frames:
            writer.append_data(np.asarray(image))
