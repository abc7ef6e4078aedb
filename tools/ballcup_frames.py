#!/usr/bin/env python3
"""A grid of frames of a stored Ball-in-a-Cup rollout, for the README.

Usage::

    python tools/ballcup_frames.py RUN_DIR OUT.png [--frames 6] [--policy best]

It replays the rollout with ``wamctl play RUN_DIR --video`` (bit-exact, the
captions are the player's: rollout, time, return, outcome) into a temporary
GIF and tiles ``--frames`` of its frames (``--columns`` per row), evenly spaced from the start of the
swing to the end of the hold, into one PNG. Nothing here draws on its own:
the picture is what ``wamctl play`` shows.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--frames", type=int, default=6, help="frames in the strip (default 6)")
    parser.add_argument("--columns", type=int, default=3, help="frames per row (default 3)")
    parser.add_argument("--policy", choices=("best", "final"), default="best")
    args = parser.parse_args(argv)
    if not (args.run_dir / "config.json").is_file():
        print(f"ballcup_frames: {args.run_dir} is not a run directory (no config.json)", file=sys.stderr)
        return 2
    for name in ("frames", "columns"):
        if getattr(args, name) < 1:
            print(f"ballcup_frames: --{name} must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        gif = Path(tmp) / "rollout.gif"
        subprocess.run([sys.executable, "-m", "wamctl", "-q", "play", str(args.run_dir), "--policy", args.policy,
                        "--video", str(gif)], check=True)
        with Image.open(gif) as video:
            n = getattr(video, "n_frames", 1)
            picks = [round(k * (n - 1) / max(1, args.frames - 1)) for k in range(args.frames)]
            frames = []
            for index in picks:
                video.seek(index)
                frames.append(video.convert("RGB").copy())
    width, height = frames[0].size
    columns = min(args.columns, len(frames))
    rows = -(-len(frames) // columns)
    strip = Image.new("RGB", (width * columns, height * rows), "white")
    for k, frame in enumerate(frames):
        strip.paste(frame, ((k % columns) * width, (k // columns) * height))
    # half size: a README strip, not a video
    strip = strip.resize((strip.width // 2, strip.height // 2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    partial = args.out.with_name(args.out.name + ".part")
    strip.save(partial, format="PNG", optimize=True)
    partial.replace(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
