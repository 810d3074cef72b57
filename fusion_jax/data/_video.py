"""A video file as an image sequence: frames read with OpenCV, sampled at a stride or a frame rate."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ._frame import DataError

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")


def is_video(path: str | Path) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_SUFFIXES


def video_frames(
    path: str | Path,
    out_dir: str | Path,
    *,
    stride: int | None = None,
    fps: float | None = None,
    max_frames: int | None = None,
) -> tuple[list[str], float]:
    """Write every ``stride``-th frame (or frames ``fps`` apart in time) as ``frame_NNNNNN.png`` into
    ``out_dir``; (their names, the video's frame rate). Default: stride 1. At most ``max_frames``.

    A file OpenCV cannot open, or one with no frame, is a DataError."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"video file not found: {path}")
    if stride is not None and fps is not None:
        raise DataError("give --video-stride or --video-fps, not both")
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise DataError(f"cannot open video {path} (OpenCV has no decoder for it, or it is not a video)")
        rate = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        if fps is not None:
            if not rate > 0:
                raise DataError(f"{path}: the video has no frame rate; give --video-stride, not --video-fps")
            step = max(1, int(round(rate / fps)))
        else:
            step = 1 if stride is None else int(stride)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        names, index = [], 0
        while max_frames is None or len(names) < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            if index % step == 0:
                if frame is None or frame.ndim != 3 or not np.all(np.array(frame.shape[:2]) >= 8):
                    raise DataError(f"{path}: frame {index} is not a colour image")
                name = f"frame_{index:06d}.png"
                if not cv2.imwrite(str(out / name), frame):
                    raise OSError(f"could not write {out / name}")
                names.append(name)
            index += 1
    finally:
        capture.release()
    if not names:
        raise DataError(f"{path}: no frame could be decoded")
    return names, rate
