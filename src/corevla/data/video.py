"""MP4 video I/O for LeRobot v3 datasets through the ffmpeg binary that imageio-ffmpeg ships.

No PyAV and no system ffmpeg: every call runs `imageio_ffmpeg.get_ffmpeg_exe()` as a
subprocess. Frames travel as raw rgb24 bytes over pipes, so nothing here is lossy except
the codec itself.

- `encode_rgb_video`: [T, H, W, 3] uint8 -> H.264 (libx264) or AV1 (libsvtav1) mp4.
- `concat_videos`: stream-copy concatenation (the ffmpeg concat demuxer, as LeRobot's own
  `concatenate_video_files`), so per-episode staging videos merge without re-encoding.
- `probe_video`: codec, size, pixel format, frame rate, time base and every packet's pts,
  read from the container (no decoding).
- `iter_rgb_frames` / `decode_rgb_video`: decode back to uint8 RGB in presentation order.
"""

from __future__ import annotations

import os
import re
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

# LeRobot's VideoEncoderConfig names ("h264", "libsvtav1", ...) -> the ffmpeg encoder we run.
_ENCODERS = {"h264": "libx264", "libx264": "libx264", "libsvtav1": "libsvtav1", "av1": "libsvtav1"}


class VideoError(RuntimeError):
    """ffmpeg failed to encode, concatenate, probe or decode a video."""


@dataclass(frozen=True)
class VideoEncoding:
    """Encoder settings, named as LeRobot's `VideoEncoderConfig` fields (recorded in info.json).

    Defaults: H.264 (libx264), yuv420p, GOP 2 (LeRobot's default keyframe interval, for fast
    random access), no B-frames, CRF 18 (visually near-lossless at 128x128).
    """

    vcodec: str = "h264"
    pix_fmt: str = "yuv420p"
    g: int = 2
    crf: int = 18
    preset: str | int | None = "medium"
    fast_decode: int = 0

    def __post_init__(self) -> None:
        if self.vcodec not in _ENCODERS:
            raise ValueError(
                f"unsupported vcodec {self.vcodec!r}: use one of {sorted(_ENCODERS)} "
                "(h264 decodes everywhere; libsvtav1 is LeRobot's own default)"
            )
        if self.pix_fmt != "yuv420p":
            raise ValueError(f"pix_fmt {self.pix_fmt!r} is not supported: use 'yuv420p'")
        if self.g < 1:
            raise ValueError(f"GOP size g must be >= 1, got {self.g}")

    @property
    def encoder(self) -> str:
        return _ENCODERS[self.vcodec]

    def codec_args(self) -> list[str]:
        args = ["-c:v", self.encoder, "-pix_fmt", self.pix_fmt, "-g", str(self.g), "-crf", str(self.crf)]
        if self.encoder == "libx264":
            args += ["-bf", "0", "-threads", "1", "-x264-params", "log-level=error"]
            if self.preset is not None:
                args += ["-preset", str(self.preset)]
            if self.fast_decode:
                args += ["-tune", "fastdecode"]
        else:  # libsvtav1
            if self.preset is not None:
                args += ["-preset", str(self.preset)]
            args += ["-svtav1-params", f"fast-decode={max(0, min(2, self.fast_decode))}:lp=1"]
        return args

    def info_fields(self) -> dict:
        """The `video.<field>` entries LeRobot records from its encoder config."""
        return {
            "video.g": self.g,
            "video.crf": self.crf,
            "video.preset": self.preset,
            "video.fast_decode": self.fast_decode,
            "video.video_backend": "pyav",
            "video.extra_options": {},
        }


@dataclass(frozen=True)
class VideoProbe:
    """What the container says about its first video stream."""

    codec: str  # e.g. "h264", "av1"
    width: int
    height: int
    pix_fmt: str
    fps: Fraction  # stream frame rate (r_frame_rate)
    time_base: Fraction
    pts: np.ndarray  # [N] int64 presentation timestamps (time_base units), sorted
    has_audio: bool

    @property
    def num_frames(self) -> int:
        return int(self.pts.shape[0])

    @property
    def timestamps(self) -> np.ndarray:
        """[N] float64 seconds."""
        return self.pts.astype(np.float64) * float(self.time_base)


def ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg
    except ImportError as e:  # pragma: no cover - a declared dependency
        raise VideoError("imageio-ffmpeg is required for video features: pip install imageio-ffmpeg") from e
    return imageio_ffmpeg.get_ffmpeg_exe()


def _run(args: list[str], *, input_bytes: bytes | None = None, what: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([ffmpeg_exe(), "-hide_banner", *args], input=input_bytes, capture_output=True)
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip().splitlines()[-5:]
        raise VideoError(f"ffmpeg failed to {what} (exit {proc.returncode}): " + " | ".join(tail))
    return proc


def encode_rgb_video(frames: np.ndarray, path: str | Path, fps: int, encoding: VideoEncoding) -> None:
    """Encode [T, H, W, 3] uint8 RGB frames into an mp4 at `fps` (frame k has pts k / fps)."""
    frames = np.ascontiguousarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(f"expected [T>=1, H, W, 3] uint8 frames, got {frames.shape} {frames.dtype}")
    t, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise ValueError(f"yuv420p video needs even height and width, got {h}x{w}")
    args = ["-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
            "-r", str(fps), "-i", "-", "-an", *encoding.codec_args(), "-f", "mp4", str(path)]  # fmt: skip
    _run(args, input_bytes=frames.tobytes(), what=f"encode {t} frames into {path}")


def concat_videos(paths: list[Path], out: Path) -> None:
    """Concatenate mp4 files of identical encoding by stream copy (no re-encode)."""
    if not paths:
        raise ValueError("concat_videos needs at least one input video")
    lst = out.with_name(out.name + ".ffconcat")
    with open(lst, "w") as f:
        f.write("ffconcat version 1.0\n")
        for p in paths:
            escaped = str(Path(p).resolve()).replace("'", "'\\''")
            f.write(f"file '{escaped}'\n")
    try:
        _run(["-loglevel", "error", "-y", "-f", "concat", "-safe", "0", "-i", str(lst), "-map", "0:v:0",
              "-c", "copy", "-movflags", "+faststart", "-f", "mp4", str(out)],
             what=f"concatenate {len(paths)} videos into {out}")  # fmt: skip
    finally:
        lst.unlink(missing_ok=True)


_STREAM_RE = re.compile(r"Stream #0:\d+(?:\[\w+\])?(?:\([^)]*\))?: Video: (\w+)[^,]*, (\w+)")
_FPS_RE = re.compile(r"([\d.]+)(k?) fps")


def probe_video(path: str | Path) -> VideoProbe:
    """Read stream parameters and every packet's pts without decoding (`-f framecrc`)."""
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    proc = _run(["-loglevel", "info", "-i", str(path), "-map", "0:v:0", "-c", "copy", "-f", "framecrc", "-"],
                what=f"probe {path}")  # fmt: skip
    out, err = proc.stdout.decode(), proc.stderr.decode(errors="replace")
    tb = dims = None
    pts = []
    for line in out.splitlines():
        if line.startswith("#tb 0:"):
            num, den = line.split(":", 1)[1].strip().split("/")
            tb = Fraction(int(num), int(den))
        elif line.startswith("#dimensions 0:"):
            dims = tuple(int(v) for v in line.split(":", 1)[1].strip().split("x"))
        elif line and not line.startswith("#"):
            fields = [f.strip() for f in line.split(",")]
            pts.append(int(fields[2]))
    m = _STREAM_RE.search(err)
    if tb is None or dims is None or m is None:
        raise VideoError(f"{path} has no readable video stream")
    fps_line = [ln for ln in err.splitlines() if "Video:" in ln][0]
    fm = _FPS_RE.search(fps_line)
    fps = Fraction(fm.group(1)) * (1000 if fm.group(2) else 1) if fm else Fraction(0)
    return VideoProbe(
        codec=m.group(1),
        width=int(dims[0]),
        height=int(dims[1]),
        pix_fmt=m.group(2),
        fps=fps,
        time_base=tb,
        pts=np.sort(np.asarray(pts, dtype=np.int64)),
        has_audio="Audio:" in err,
    )


def iter_rgb_frames(path: str | Path, height: int, width: int, batch: int = 64) -> Iterator[np.ndarray]:
    """Decode a video to uint8 RGB in presentation order, yielding [<=batch, H, W, 3] arrays.

    `-fps_mode passthrough` keeps ffmpeg from duplicating or dropping frames.
    """
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video file not found: {path}")
    frame_bytes = height * width * 3
    cmd = [ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-threads", "1", "-i", str(path),
           "-map", "0:v:0", "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{width}x{height}", "-"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout is not None
        while True:
            buf = proc.stdout.read(frame_bytes * batch)
            if not buf:
                break
            if len(buf) % frame_bytes:
                raise VideoError(f"{path}: decoder returned a partial frame ({len(buf) % frame_bytes} bytes)")
            yield np.frombuffer(buf, np.uint8).reshape(-1, height, width, 3)
        proc.wait()
        if proc.returncode != 0:
            err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
            raise VideoError(f"ffmpeg failed to decode {path}: {err[-500:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def decode_rgb_video(path: str | Path, height: int, width: int) -> np.ndarray:
    """All frames of a video as [N, H, W, 3] uint8."""
    chunks = list(iter_rgb_frames(path, height, width))
    if not chunks:
        return np.zeros((0, height, width, 3), np.uint8)
    return np.concatenate(chunks)


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
