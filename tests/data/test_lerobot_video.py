"""Video frames decoded by seeking: the same frames as decoding the whole file, a GOP's worth of decoding per random
access (never the file), a bounded number of open files, and per-process decoders in DataLoader workers."""

from __future__ import annotations

import os
import pickle
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
import torch

from acot.data.reader import LeRobotDataset
from acot.data.writer import LeRobotWriter

CAM = "observation.images.cam"


def frames(episode: int, n: int, size: int = 32) -> np.ndarray:
    """Frames that differ from their neighbours everywhere (a wrong frame cannot pass for the right one)."""
    y, x = np.mgrid[:size, :size]
    t = np.arange(n)[:, None, None] + 50 * episode
    return np.stack([(x * 8 + t * 29) % 256, (y * 8 + t * 53) % 256, (x * y + t * 71) % 256], -1).astype(np.uint8)


def write(root: Path, lengths=(40, 30, 50), video_file_mb: float = 200) -> LeRobotDataset:
    features = {CAM: {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"]},
                "action": {"dtype": "float32", "shape": [2], "names": None}}  # fmt: skip
    with LeRobotWriter(root, fps=10, features=features, video_file_mb=video_file_mb) as w:
        for e, n in enumerate(lengths):
            w.add_episode({CAM: frames(e, n), "action": np.zeros((n, 2))}, task="t")
        w.finalize()
    return LeRobotDataset(root)


def decode_all(path: Path) -> np.ndarray:
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def reencode(path: Path, gop: int) -> None:
    """The same frames as H.264 with long GOPs and B-frames (decode order differs from display order)."""
    images = decode_all(path)
    with av.open(str(path), mode="w") as out:
        stream = out.add_stream("libx264", rate=10, options={"g": str(gop), "bf": "3", "crf": "10"})
        stream.height, stream.width, stream.pix_fmt = 32, 32, "yuv420p"
        for i, img in enumerate(images):
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, 10)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


@pytest.mark.parametrize("gop", [None, 25], ids=["lerobot_av1_gop2", "h264_gop25_bframes"])
def test_random_access_gives_the_frames_of_a_full_decode_decoding_one_gop(tmp_path, gop):
    ds = write(tmp_path / "ds")
    path = ds.episodes[0].video[CAM].path
    if gop is not None:
        reencode(path, gop)
        ds = LeRobotDataset(tmp_path / "ds")
    full = decode_all(path)
    assert len(full) == len(ds) == 120
    rows = np.random.default_rng(0).permutation(len(ds))
    decoder = ds._videos.decoder(path)
    per_access = []
    for row in rows:
        before = decoder.decoded
        np.testing.assert_array_equal(ds.image(CAM, int(row)), full[row], err_msg=f"row {row}")
        per_access.append(decoder.decoded - before)
    # A random frame costs at most a GOP (plus the encoder's reordering delay), not the 120 frames of the file.
    assert max(per_access) <= (gop or 2) + 4, max(per_access)
    # Reading on in order continues the decoding instead of seeking again.
    seeks = decoder.seeks
    for row in range(len(ds)):
        np.testing.assert_array_equal(ds.image(CAM, row), full[row])
    assert decoder.seeks - seeks <= 1


def test_open_files_stay_bounded_and_each_episode_finds_its_file(tmp_path):
    ds = write(tmp_path / "ds", lengths=(20, 20, 20, 20, 20), video_file_mb=0.001)
    files = {e.video[CAM].path for e in ds.episodes}
    assert len(files) >= 3
    small = LeRobotDataset(tmp_path / "ds", max_open_videos=2)
    source = np.concatenate([frames(e, 20) for e in range(5)]).astype(int)
    for ep in small.episodes:
        for i in (0, ep.length - 1, ep.length // 2):
            got, span = small.image(CAM, ep.start + i), ep.video[CAM]
            np.testing.assert_array_equal(got, decode_all(span.path)[round(span.from_timestamp * 10) + i])
            assert np.abs(source - got).mean(axis=(1, 2, 3)).argmin() == ep.start + i  # the frame recorded there
            assert len(small._videos) <= 2


class Frames(torch.utils.data.Dataset):
    """Rows' frames, and whether the decoder that gave each was opened by the process that used it."""

    def __init__(self, ds: LeRobotDataset):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, row: int) -> tuple[torch.Tensor, bool]:
        image = self.ds.image(CAM, row)
        own = self.ds._videos.decoder(self.ds.episodes[0].video[CAM].path).pid == os.getpid()
        return torch.from_numpy(image), own


def test_dataloader_workers_decode_on_their_own(tmp_path):
    ds = write(tmp_path / "ds", lengths=(30, 30))
    want = np.stack([ds.image(CAM, i) for i in range(len(ds))])  # the parent has open decoders before forking
    assert len(ds._videos) == 1
    # A worker stuck on what it inherited (a converter's or decoder's threads) fails here instead of hanging.
    loader = torch.utils.data.DataLoader(Frames(ds), batch_size=8, num_workers=2, shuffle=False, timeout=30)
    batches = list(loader)
    np.testing.assert_array_equal(torch.cat([b[0] for b in batches]).numpy(), want)
    assert all(b[1].all() for b in batches)  # each worker decodes with decoders it opened, not the parent's
    # Pickled for a spawned worker: the decoders stay behind, the copy opens its own.
    copy = pickle.loads(pickle.dumps(ds))
    assert len(copy._videos) == 0
    np.testing.assert_array_equal(copy.image(CAM, 45), want[45])
