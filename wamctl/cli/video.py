"""Frames of a Ball-in-a-Cup rollout for ``wamctl play --video``: the camera, a caption, progress."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

log = logging.getLogger(__name__)


class FrameGrabber:
    """``observer`` of an episode: renders the scene camera every 1/fps seconds.

    After the rollout, :meth:`finish` writes the caption on every frame (what was
    played, the time, its return and whether the ball is in the cup: known only
    once the rollout is over).

    Parameters
    ----------
    backend : MujocoBackend
        Opened, with the Ball-in-a-Cup scene.
    fps : int
    width, height : int
        Pixels.
    """

    def __init__(self, backend: Any, fps: int, width: int, height: int) -> None:
        import mujoco

        from wamctl.tasks.ballcup.scene import VIDEO_CAMERA

        try:
            self.renderer = mujoco.Renderer(backend.model, height, width)
        except Exception as err:  # GL context creation fails in assorted ways
            raise ConfigError(f"cannot render offscreen ({err}); MUJOCO_GL="
                              f"{os.environ.get('MUJOCO_GL')!r} (EGL needs libEGL/Mesa)",
                              field="--video") from err
        self.backend, self.camera = backend, VIDEO_CAMERA
        self.every = max(1, int(round(1.0 / (fps * backend.period))))
        self.frames: list[np.ndarray] = []
        self.times: list[float] = []
        self.caption = ""

    def __call__(self, tick: int, _: Any) -> None:
        if tick % self.every == 0:
            self.renderer.update_scene(self.backend.data, camera=self.camera)
            self.frames.append(self.renderer.render().copy())
            self.times.append((tick + 1) * self.backend.period)

    def finish(self, result: Any) -> None:
        """Caption every frame with the rollout's facts."""
        from PIL import Image, ImageDraw

        if result.failed:
            outcome = "FAILED: " + str((result.info.get("fault") or {}).get("quantity", "fault"))
        else:
            outcome = "ball in the cup" if result.success else "missed"
        miss = result.info.get("miss_m")
        facts = f"return {result.ret:.3f}" + ("" if miss is None else f"  miss {100 * miss:.1f} cm") + f"  {outcome}"
        crossing = result.info.get("crossing_tick")
        for k, frame in enumerate(self.frames):
            image = Image.fromarray(frame)
            draw = ImageDraw.Draw(image)
            t = self.times[k]
            lines = [self.caption, f"t = {t:4.2f} s", facts]
            if crossing is not None and t >= crossing * self.backend.period:
                lines[1] += "   (the ball has passed the rim)"
            y = 6
            for line in lines:
                draw.rectangle([4, y - 1, 6 + 6 * len(line), y + 11], fill=(0, 0, 0))
                draw.text((6, y), line, fill=(255, 255, 255))
                y += 14
            self.frames[k] = np.asarray(image)

    def write(self, path: Path, fps: int) -> Path:
        import imageio.v3 as iio

        from ..store import atomic_write_bytes

        if not self.frames:
            raise ConfigError("no frame was rendered (the rollout was shorter than one frame)", field="--video")
        frames = np.stack(self.frames)
        log.info("encoding %d frames to %s ...", len(self.frames), path)
        if path.suffix.lower() == ".gif":
            data = iio.imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)
        else:
            data = iio.imwrite("<bytes>", frames, extension=".mp4", fps=fps)
        self.renderer.close()
        return atomic_write_bytes(path, data)


class VideoProgress:
    """``observer`` showing the rendered ticks as a progress bar on stderr."""

    def __init__(self, total: int) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from .common import progress_shown

        self.progress = Progress(TextColumn("[bold]rendering[/] ticks"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=Console(stderr=True), transient=False,
                                 disable=not progress_shown())
        self.task = self.progress.add_task("ticks", total=total)
        self.progress.start()

    def __call__(self, tick: int, _: Any) -> None:
        if tick % 25 == 0:
            self.progress.update(self.task, completed=tick + 1)

    def close(self) -> None:
        self.progress.update(self.task, completed=self.progress.tasks[0].total)
        self.progress.stop()


__all__ = ["FrameGrabber", "VideoProgress"]
