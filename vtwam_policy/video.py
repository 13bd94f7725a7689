"""Videos: rollouts and demonstration frames to mp4 (PyAV, H.264 or AV1) or GIF, and mp4 back to frames.

One writer serves the evaluation videos (``env.render()`` frames, the wrist view beside both tactile panels)
and the LeRobot export's wrist-camera streams (:mod:`vtwam_policy.lerobot`). Files are written atomically
(a temporary file beside the target, then renamed), so a killed run leaves no half-written video.
"""

from __future__ import annotations

import os
import tempfile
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

    The format follows the suffix: ``.mp4`` goes through :class:`Mp4Writer` (``codec``, ``crf``, ``gop`` as
    there), ``.gif`` writes an animated GIF (Pillow).
    """
    frames = _check_frames(frames)
    path = Path(path)
    if path.suffix == ".gif":
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, lambda temporary: _write_gif(frames, temporary, fps))
    elif path.suffix == ".mp4":
        with Mp4Writer(path, fps, codec=codec, crf=crf, gop=gop) as writer:
            writer.write(frames)
    else:
        raise ValueError(f"video path must end in .mp4 or .gif, got {path}")
    return path


def _write_gif(frames: np.ndarray, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    duration_ms = int(round(1000 / fps))
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)


class Mp4Writer:
    """Stream frames into one mp4, written atomically: into a temporary file beside ``path``, renamed over
    ``path`` when the ``with`` block ends without an error (and removed if it ends with one).

    ``codec``: ``"h264"`` or ``"av1"`` (yuv420p; an odd height or width is padded by one edge row/column).
    ``crf``: constant quality, lower is better (23 is H.264's default, 30 LeRobot's AV1 default). ``gop``:
    frames between key frames (default the encoder's; a small one makes seeking to any frame cheap, which a
    dataset reader wants). Frame ``k`` of the file has presentation time ``k / fps`` exactly.
    """

    def __init__(
        self, path: str | os.PathLike, fps: int | float, codec: str = "h264", crf: int = 23, gop: int | None = None
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if codec not in CODECS:
            raise ValueError(f"unknown codec {codec!r}; known: {sorted(CODECS)}")
        self.path = Path(path)
        if self.path.suffix != ".mp4":
            raise ValueError(f"Mp4Writer writes .mp4 files, got {self.path}")
        self.fps, self.codec, self.crf, self.gop = fps, codec, crf, gop
        self.frames_written = 0
        self._container = None
        self._stream = None

    def __enter__(self) -> Mp4Writer:
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
        os.close(handle)
        self._temporary = Path(temporary)
        self._container = av.open(temporary, mode="w", format="mp4")
        return self

    def _open_stream(self, height: int, width: int) -> None:
        rate = Fraction(self.fps).limit_denominator(1001)
        self._time_base = 1 / rate
        stream = self._container.add_stream(CODECS[self.codec], rate=rate)
        stream.width, stream.height = width + width % 2, height + height % 2
        stream.pix_fmt = PIX_FMT
        stream.time_base = self._time_base
        options = {"crf": str(self.crf)}
        if self.codec == "av1":
            options["preset"] = "8"  # (SVT-AV1's speed preset: 8 of 0-13 keeps an export quick)
        stream.options = options
        if self.gop is not None:
            stream.codec_context.gop_size = self.gop
        self._stream = stream

    def write(self, frames) -> None:
        """Append ``frames``: (N, H, W, 3) or one (H, W, 3) uint8 RGB, all of the first frame's size."""
        import av

        frames = np.asarray(frames)
        frames = _check_frames(frames[None] if frames.ndim == 3 else frames)
        if self._stream is None:
            self._size = frames.shape[1:3]
            self._open_stream(*self._size)
        elif frames.shape[1:3] != self._size:
            raise ValueError(f"frame size {frames.shape[1:3]} differs from the video's {self._size}")
        for frame in _even(frames):
            picture = av.VideoFrame.from_ndarray(frame, format="rgb24")
            picture.pts, picture.time_base = self.frames_written, self._time_base
            self._container.mux(self._stream.encode(picture))
            self.frames_written += 1

    def __exit__(self, error_type, error, traceback) -> None:
        try:
            if error_type is None:
                if self._stream is None:
                    raise ValueError(f"no frames were written to {self.path}")
                self._container.mux(self._stream.encode())  # flush the encoder's delayed frames
            self._container.close()
            if error_type is None:
                os.replace(self._temporary, self.path)
        finally:
            self._temporary.unlink(missing_ok=True)


def iter_video(path: str | os.PathLike):
    """The frames of an mp4, one (H, W, 3) uint8 RGB array at a time, in presentation order (PyAV)."""
    import av

    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            yield frame.to_ndarray(format="rgb24")


def read_video(path: str | os.PathLike) -> np.ndarray:
    """Every frame of an mp4 as (T, H, W, 3) uint8 RGB."""
    frames = list(iter_video(path))
    if not frames:
        raise ValueError(f"{path} holds no video frames")
    return np.stack(frames)
