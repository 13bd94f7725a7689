"""Videos: mp4 (H.264, AV1) and GIF round trips keep the frames, odd sizes are padded, bad input is refused."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from vtwam_policy.video import read_video, write_video


def _moving_square(frames: int, height: int = 64, width: int = 96) -> np.ndarray:
    """A smooth gradient (the kind of content a wrist camera gives) with a white 8-pixel square that moves
    4 pixels to the right each frame, so that every decoded frame can be told from its neighbours."""
    y, x = np.mgrid[0:height, 0:width]
    background = np.stack([x * 2 % 256, y * 3 % 256, np.full_like(x, 60)], axis=-1) // 2
    clip = np.repeat(background[None], frames, axis=0).astype(np.uint8)
    for t in range(frames):
        clip[t, 8:16, 4 * t % (width - 8) : 4 * t % (width - 8) + 8] = 255
    return clip


def _square_column(frame: np.ndarray) -> float:
    """The column [px] of the white square's centre."""
    white = (frame[8:16].min(axis=-1) > 200).sum(axis=0)
    return float((white * np.arange(frame.shape[1])).sum() / white.sum())


@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_mp4_round_trip_keeps_every_frame_close(tmp_path, codec):
    frames = _moving_square(20)
    path = write_video(frames, tmp_path / f"clip-{codec}.mp4", fps=30, codec=codec, crf=18)
    decoded = read_video(path)
    assert decoded.shape == frames.shape and decoded.dtype == np.uint8
    error = np.abs(decoded.astype(int) - frames.astype(int)).mean(axis=(1, 2, 3))
    assert error.max() < 4.0  # (8-bit levels) lossy, but every frame is the one written, in order
    columns = [_square_column(frame) for frame in decoded]  # in order, none dropped or repeated
    assert np.allclose(columns, [_square_column(frame) for frame in frames], atol=0.5)
    assert list(tmp_path.iterdir()) == [path]  # nothing temporary left beside it


def test_odd_sizes_are_padded_and_gif_keeps_frame_count(tmp_path):
    odd = _moving_square(3, height=63, width=95)
    decoded = read_video(write_video(odd, tmp_path / "odd.mp4", fps=15))
    assert decoded.shape == (3, 64, 96, 3)
    gif = write_video(odd, tmp_path / "odd.gif", fps=15)
    with Image.open(gif) as image:
        assert image.n_frames == 3 and image.size == (95, 63)


def test_bad_video_input_is_refused(tmp_path):
    frames = _moving_square(2)
    with pytest.raises(ValueError, match="uint8"):
        write_video(frames.astype(np.float32), tmp_path / "a.mp4", fps=30)
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        write_video(frames[..., 0], tmp_path / "a.mp4", fps=30)
    with pytest.raises(ValueError, match="fps"):
        write_video(frames, tmp_path / "a.mp4", fps=0)
    with pytest.raises(ValueError, match="codec"):
        write_video(frames, tmp_path / "a.mp4", fps=30, codec="vp9")
    with pytest.raises(ValueError, match=".mp4 or .gif"):
        write_video(frames, tmp_path / "a.avi", fps=30)
    assert not any(tmp_path.iterdir())
