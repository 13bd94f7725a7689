"""Videos: rollouts and demonstration frames to mp4 (PyAV, H.264 or AV1) or GIF, and mp4 back to frames.

One writer serves the evaluation videos (``env.render()`` frames, the wrist view beside both tactile panels)
and the LeRobot export's wrist-camera streams (:mod:`vtwam_policy.lerobot`). Files are written atomically
(a temporary file beside the target, then renamed), so a killed run leaves no half-written video.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from vtwam_policy.model import _atomic_write

#: codecs :func:`write_video` encodes with (the PyAV wheels carry both encoders): H.264 plays everywhere;
#: AV1 (SVT-AV1) is LeRobot's default and ~30 % smaller at equal quality
CODECS = {"h264": "libx264", "av1": "libsvtav1"}
PIX_FMT = "yuv420p"


def _check_frames(frames) -> np.ndarray:
    array = np.asarray(frames)
    if array.ndim != 4 or array.shape[-1] != 3 or array.shape[0] == 0:
        raise ValueError(f"frames must be a non-empty (T, H, W, 3) sequence, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 RGB, got {array.dtype}")
    return array


def _even(frames: np.ndarray) -> np.ndarray:
    """yuv420p needs even width and height: repeat the last row/column where one is odd."""
    height, width = frames.shape[1:3]
    return np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)), mode="edge")


def write_video(
    frames, path: str | os.PathLike, fps: float, codec: str = "h264", crf: int = 23, gop: int | None = None
) -> Path:
    """Write ``frames`` (T, H, W, 3) uint8 RGB as a video at ``fps`` frames per second; returns the path.

    The format follows the suffix: ``.mp4`` encodes with ``codec`` (``"h264"`` or ``"av1"``, yuv420p, constant
    quality ``crf``: lower is better, 23 is H.264's default; an odd height or width is padded by one edge
    row/column), ``.gif`` writes an animated GIF (Pillow). ``gop``: frames between key frames (default the
    encoder's; a small one makes seeking to any frame cheap, which a dataset reader wants).
    """
    frames = _check_frames(frames)
    path = Path(path)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        _atomic_write(path, lambda temporary: _write_gif(frames, temporary, fps))
    elif path.suffix == ".mp4":
        if codec not in CODECS:
            raise ValueError(f"unknown codec {codec!r}; known: {sorted(CODECS)}")
        _atomic_write(path, lambda temporary: _write_mp4(_even(frames), temporary, fps, CODECS[codec], crf, gop))
    else:
        raise ValueError(f"video path must end in .mp4 or .gif, got {path}")
    return path


def _write_gif(frames: np.ndarray, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    duration_ms = int(round(1000 / fps))
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)


def _write_mp4(frames: np.ndarray, path: Path, fps: float, encoder: str, crf: int, gop: int | None) -> None:
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
    rate = Fraction(fps).limit_denominator(1001)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(encoder, rate=rate)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = PIX_FMT
        stream.options = {"crf": str(crf)}
        if gop is not None:
            stream.codec_context.gop_size = gop
        if encoder == "libsvtav1":
            stream.options |= {"preset": "8"}  # (SVT-AV1's speed preset: 8 of 0-13 keeps the export quick)
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():  # flush the encoder's delayed frames
            container.mux(packet)


def read_video(path: str | os.PathLike) -> np.ndarray:
    """Every frame of an mp4 as (T, H, W, 3) uint8 RGB (PyAV)."""
    import av

    with av.open(str(path)) as container:
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    if not frames:
        raise ValueError(f"{path} holds no video frames")
    return np.stack(frames)
