"""Animations of an episode: MPE frames drawn with matplotlib, captions on rendered frames,
written as a GIF (Pillow) or an MP4 (matplotlib's ffmpeg writer, when ffmpeg is installed).

Every frame of a film is written: each carries its step in its caption, so no two consecutive
frames are identical (Pillow's GIF writer merges identical consecutive frames into one), and
``write_animation`` checks the count it wrote.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

FORMATS = ("gif", "mp4")
# A GIF's frame delays are whole hundredths of a second, and browsers show delays under two
# hundredths as ten: a GIF plays at most 50 frames per second.
GIF_MAX_FPS = 50


class AnimationError(RuntimeError):
    """An animation that cannot be made here; the message is one line."""


def mpe_frames(
    positions: np.ndarray,
    radii: np.ndarray,
    colours: np.ndarray,
    num_agents: int,
    rewards: np.ndarray,
    title: str,
    size: int = 320,
) -> list[np.ndarray]:
    """RGB frames [H, W, 3] of an MPE episode.

    positions: [T, entities, 2] (agents first, then landmarks); radii: [entities];
    colours: [entities, 3] in 0..255; rewards: [T], the team reward of each step.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    extent = max(1.0, float(np.abs(positions).max()) + float(radii.max()) + 0.1)
    frames = []
    total = 0.0
    for t in range(positions.shape[0]):
        figure = Figure(figsize=(size / 80, size / 80), dpi=80)
        canvas = FigureCanvasAgg(figure)
        axes = figure.add_axes((0, 0, 1, 1))
        axes.set_xlim(-extent, extent)
        axes.set_ylim(-extent, extent)
        axes.set_aspect("equal")
        axes.set_xticks([])
        axes.set_yticks([])
        entities = positions.shape[1]
        for i in [*range(num_agents, entities), *range(num_agents)]:  # agents drawn on top
            colour = np.clip(colours[i] / 255.0, 0.0, 1.0)
            circle = Circle(
                positions[t, i], radii[i], color=colour, alpha=1.0 if i < num_agents else 0.6
            )
            axes.add_patch(circle)
        if t > 0:
            total += float(rewards[t - 1])
        axes.text(
            -extent * 0.95, extent * 0.88, f"{title}  step {t}  return {total:.2f}", fontsize=7
        )
        canvas.draw()
        frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return frames


def caption_frames(frames: Sequence[np.ndarray], rewards: np.ndarray, title: str) -> list:
    """Copies of RGB frames [H, W, 3] (uint8) with ``title``, the step and the return so far
    written in their top-left corner; frame t shows the state before step t, after the
    rewards [T] of the steps before it."""
    from PIL import Image, ImageDraw

    captioned = []
    total = 0.0
    for t, frame in enumerate(frames):
        if t > 0:
            total += float(rewards[t - 1])
        image = Image.fromarray(np.asarray(frame, np.uint8))
        draw = ImageDraw.Draw(image)
        text = f"{title}  step {t}  return {total:.2f}"
        left, top, right, bottom = draw.textbbox((4, 4), text)
        draw.rectangle((left - 2, top - 2, right + 2, bottom + 2), fill=(255, 255, 255))
        draw.text((4, 4), text, fill=(0, 0, 0))
        captioned.append(np.asarray(image))
    return captioned


def check_fps(animation_format: str, fps: int) -> None:
    """ValueError (a configuration error) for a frame rate the format cannot play."""
    if animation_format == "gif" and fps > GIF_MAX_FPS:
        raise ValueError(
            f"fps={fps}: a GIF plays at most {GIF_MAX_FPS} frames per second; "
            "lower fps or use format=mp4"
        )


def gif_durations(count: int, fps: int) -> list[int]:
    """Delays in milliseconds of ``count`` GIF frames at ``fps``: whole hundredths of a second
    chosen so that frame t starts at t / fps seconds rounded to a hundredth (20 fps: 50 ms
    each; 30 fps: 30, 40, 30, 30, 40, ... ms)."""
    starts = [round(100 * t / fps) for t in range(count + 1)]
    return [10 * (b - a) for a, b in zip(starts[:-1], starts[1:], strict=True)]


def write_animation(frames: Sequence[np.ndarray], path: Path, fps: int) -> Path:
    """Write RGB frames [H, W, 3] (uint8) to ``path`` (.gif or .mp4), every frame, at ``fps``.

    A GIF whose encoder merged identical consecutive frames (uncaptioned frames that repeat)
    is removed and an ``AnimationError`` raised: a film never drops frames silently.
    """
    if not frames:
        raise AnimationError("no frames to write")
    suffix = path.suffix.lstrip(".")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == "gif":
        from PIL import Image

        check_fps("gif", fps)
        images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        images[0].save(
            path,
            save_all=True,
            append_images=images[1:],
            duration=gif_durations(len(images), fps),
            loop=0,
        )
        with Image.open(path) as written:
            count = written.n_frames
        if count != len(images):
            path.unlink()
            raise AnimationError(
                f"the GIF encoder merged {len(images) - count} identical consecutive frame(s) "
                f"of {len(images)}; caption the frames (caption_frames) or use format=mp4"
            )
        return path
    if suffix == "mp4":
        from matplotlib import animation
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        if not animation.writers.is_available("ffmpeg"):
            raise AnimationError("format=mp4 needs ffmpeg on the PATH; use format=gif")
        height, width = np.asarray(frames[0]).shape[:2]
        figure = Figure(figsize=(width / 100, height / 100), dpi=100)
        FigureCanvasAgg(figure)
        axes = figure.add_axes((0, 0, 1, 1))
        axes.set_axis_off()
        image = axes.imshow(frames[0])
        writer = animation.FFMpegWriter(fps=fps)
        with writer.saving(figure, str(path), dpi=100):
            for frame in frames:
                image.set_data(frame)
                writer.grab_frame()
        return path
    raise AnimationError(f"unknown animation format {suffix!r}; valid choices: gif, mp4")
