"""Video files of LeRobot datasets and of rollout reports, through PyAV: probing, frame-accurate decoding by
seeking, and writing mp4 files.

A frame is decoded by seeking to the keyframe before it and decoding forward, with a few open files per process.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import numpy as np

from acot.data.format import REPORT_VIDEO, DatasetError


def probe_video(path: Path, what: str) -> tuple[int, int, int]:
    """(frames, height, width) of a video file from its container metadata."""
    import av

    if not path.is_file():
        raise DatasetError(f"{path}: video file not found ({what})")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: no video stream ({what})")
            stream = container.streams.video[0]
            frames = stream.frames
            if not frames:  # containers without a frame count: from the duration
                rate = float(stream.average_rate or stream.base_rate or 0)
                if stream.duration is not None:
                    frames = round(float(stream.duration * stream.time_base) * rate)
                elif container.duration is not None:
                    frames = round(container.duration / av.time_base * rate)
            return int(frames), stream.codec_context.height, stream.codec_context.width
    except av.error.FFmpegError as exc:
        raise DatasetError(f"{path}: cannot open video ({exc}; {what})") from None


_REFORMAT_THREADS = True  # PyAV >= 16 takes `threads`; LeRobot 0.6.1 pins PyAV < 16, which does not


def _to_rgb(reformatter, frame) -> np.ndarray:
    """One decoded frame -> "h w 3" uint8, single-threaded conversion where this PyAV allows it."""
    global _REFORMAT_THREADS
    if _REFORMAT_THREADS:
        try:
            return reformatter.reformat(frame, format="rgb24", threads=1).to_ndarray()
        except TypeError:
            _REFORMAT_THREADS = False
    return reformatter.reformat(frame, format="rgb24").to_ndarray()


class VideoDecoder:
    """One open video file: seek to the keyframe at or before a time, decode forward to it.

    Holds the container, the codec's own reference frames and the last frame returned, never the decoded file. A
    request at most a GOP (the keyframe spacing seen so far) ahead of the last one decodes on without a new seek:
    that costs no more frames than the seek would."""

    def __init__(self, path: Path):
        import av

        self.path, self.pid = path, os.getpid()
        try:
            self.container = av.open(str(path))
        except FileNotFoundError:
            raise DatasetError(f"{path}: video file not found") from None
        except av.error.FFmpegError as exc:
            raise DatasetError(f"{path}: cannot open video ({exc})") from None
        if not self.container.streams.video:
            raise DatasetError(f"{path}: no video stream")
        self.stream = self.container.streams.video[0]
        self.time_base = float(self.stream.time_base)
        # No helper threads, neither decoding nor converting (DataLoader workers are the parallelism): a process
        # forked while a decoder thread is mid-work inherits its locks without the thread; and PyAV's default RGB
        # converter is cached per thread with a pool of swscale threads, which a forked worker would wait for
        # forever. So one single-threaded converter per decoder, each decoder owned by one process.
        self.stream.codec_context.thread_count = 1
        self._rgb = av.video.reformatter.VideoReformatter()
        self._frames = None  # the decoding iterator since the last seek
        self._time: float | None = None  # time of the last frame taken from it
        self._image: np.ndarray | None = None
        self._back = 0.0  # how far before the target the last seek went
        self._key: float | None = None  # time of the last keyframe decoded since the seek
        self.gop = 0  # the longest keyframe spacing seen, in frames
        self.decoded = 0  # frames decoded since open (what the seeking saves is visible in tests)
        self.seeks = 0
        self.lock = threading.Lock()

    def frame(self, t: float, fps: float) -> np.ndarray:
        """uint8 "h w c" frame shown at time `t` (seconds): the frame whose time is within half a frame of it."""
        import av

        tol = 0.5 / fps
        if self._time is not None and abs(self._time - t) < tol:
            return self._image
        ahead = self._frames is not None and self._time is not None and 0 < t - self._time <= max(self.gop, 1) / fps
        try:
            if not ahead:
                self._seek(t, back=0.0)
            return self._decode_to(t, fps)
        except av.error.FFmpegError as exc:
            self._frames = self._time = None
            raise DatasetError(f"{self.path}: cannot decode video at {t:.4f} s ({exc})") from None

    def _seek(self, t: float, back: float) -> None:
        self.container.seek(max(0, int((t - back) / self.time_base)), backward=True, any_frame=False,
                            stream=self.stream)  # fmt: skip
        self.seeks += 1
        self._frames, self._time, self._back, self._key = self.container.decode(self.stream), None, back, None

    def _decode_to(self, t: float, fps: float) -> np.ndarray:
        tol = 0.5 / fps
        fresh = self._time is None  # just after a seek: the first frame says whether it landed early enough
        while True:
            frame = next(self._frames, None)
            if frame is None:
                self._frames = self._time = None
                raise DatasetError(f"{self.path}: ends before {t:.4f} s")
            self.decoded += 1
            if frame.pts is None:
                continue
            ft = float(frame.pts) * self.time_base
            if frame.key_frame:
                if self._key is not None:
                    self.gop = max(self.gop, round((ft - self._key) * fps))
                self._key = ft
            if fresh and ft > t + tol and self._back < t:
                # The seek landed past the target (an index by decode time, reordered frames): start earlier.
                self._seek(t, back=max(2 * self._back, 1.0))
                continue
            fresh = False
            if ft < t - tol:
                continue
            if ft > t + tol:
                self._frames = self._time = None
                raise DatasetError(f"{self.path}: no frame at {t:.4f} s (the next one is at {ft:.4f} s)")
            self._time, self._image = ft, _to_rgb(self._rgb, frame)
            return self._image

    def close(self) -> None:
        self._frames = None
        self.container.close()


class VideoFiles:
    """The open video files of one process, the least recently used closed first.

    Not shared between processes: a DataLoader worker (forked or spawned) starts with none of its own."""

    def __init__(self, max_open: int = 8):
        self.max_open = max(1, max_open)
        self._open: OrderedDict[Path, VideoDecoder] = OrderedDict()
        self._pid = os.getpid()
        self._lock = threading.Lock()

    def decoder(self, path: Path) -> VideoDecoder:
        with self._lock:
            if self._pid != os.getpid():  # inherited through fork: the parent's decoders are not ours to use
                self._open, self._pid = OrderedDict(), os.getpid()
            dec = self._open.pop(path, None) or VideoDecoder(path)
            self._open[path] = dec
            while len(self._open) > self.max_open:
                self._open.popitem(last=False)[1].close()
            return dec

    def frame(self, path: Path, t: float, fps: float) -> np.ndarray:
        dec = self.decoder(path)
        with dec.lock:
            return dec.frame(t, fps)

    def __len__(self) -> int:
        return len(self._open) if self._pid == os.getpid() else 0

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["max_open"])


class VideoFile:
    """One mp4 being written: frames 1/fps apart from time 0, yuv420p, `encoding` = {"codec", "options"}."""

    def __init__(self, path: Path, fps: int, height: int, width: int, encoding: dict):
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only, not its banner for every file
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames, self.bytes, self.packets = path, fps, 0, 0, 0
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(encoding["codec"], rate=fps, options=dict(encoding["options"]))
        self.stream.height, self.stream.width = height, width
        self.stream.pix_fmt = "yuv420p"

    def write(self, images: np.ndarray) -> None:
        import av

        for img in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            self.frames += 1
            self._mux(self.stream.encode(frame))

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.packets += 1
            self.container.mux(packet)

    def size(self) -> float:
        """Bytes written, plus the frames the encoder still holds (SVT-AV1 looks ahead) at the average so far."""
        return self.bytes + (self.frames - self.packets) * (self.bytes / self.packets if self.packets else 0.0)

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


def encode_video(path: Path, frames: np.ndarray, fps: int, encoding: dict = REPORT_VIDEO) -> None:
    """uint8 "n h w c" frames -> an mp4 at `path` (H.264 by default, for rollout videos people watch)."""
    video = VideoFile(Path(path), fps, *frames.shape[1:3], encoding)
    try:
        video.write(frames)
    finally:
        video.close()


def video_info(path: Path, encoding: dict) -> dict:
    """features[camera]["info"] as LeRobot records it for its own videos: what the file's stream says, then the
    encoder settings."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {
            "video.height": stream.height, "video.width": stream.width, "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt, "video.fps": int(stream.base_rate), "video.channels": 3,
            "has_audio": bool(container.streams.audio),
        }  # fmt: skip
    options = {k: int(v) for k, v in encoding["options"].items()}
    return info | {
        "video.g": options.get("g"), "video.crf": options.get("crf"), "video.preset": options.get("preset"),
        "video.fast_decode": 0, "video.video_backend": "pyav", "video.extra_options": {}, "is_depth_map": False,
    }  # fmt: skip
