import pytest

from acot.checkpoints import CheckpointError, load_checkpoint_parts
from acot.data.format import DatasetError
from acot.data.reader import LeRobotDataset
from acot.files import read_json


class DomainError(ValueError):
    pass


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "gone"),
        (b"{'a': 1}", "not valid JSON"),
        (b"\xff\xfe\x00", "not valid JSON"),
        (b"[1, 2]", "expected a JSON object at the top level, got list"),
    ],  # fmt: skip
)
def test_read_json_names_the_file_and_the_problem(tmp_path, content, message):
    path = tmp_path / "meta.json"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DomainError, match=message) as info:
        read_json(path, DomainError, "gone")
    assert str(path) in str(info.value)


def test_read_json_returns_the_object(tmp_path):
    (tmp_path / "a.json").write_text('{"x": [1, 2], "y": {"z": null}}')
    assert read_json(tmp_path / "a.json") == {"x": [1, 2], "y": {"z": None}}


def test_callers_raise_their_own_error(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text("[]")
    with pytest.raises(DatasetError, match="info.json: expected a JSON object"):
        LeRobotDataset(tmp_path)
    for name in ("model.safetensors", "config.json", "norm_stats.json"):
        (tmp_path / name).write_text("{")
    with pytest.raises(CheckpointError, match="config.json: not valid JSON"):
        load_checkpoint_parts(tmp_path)


def test_write_json_replaces_the_file_whole_or_not_at_all(tmp_path, monkeypatch):
    from pathlib import Path

    from acot.files import write_json

    path = tmp_path / "budget.json"
    write_json(path, {"collect_s": 1.5})
    write_json(path, {"collect_s": 2.5, "train_s": 3.0})
    assert read_json(path) == {"collect_s": 2.5, "train_s": 3.0} and sorted(tmp_path.iterdir()) == [path]

    def killed_mid_write(self, text, *args, **kwargs):
        open(self, "w").write(text[: len(text) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        write_json(path, {"collect_s": 9.0, "train_s": 9.0})
    assert read_json(path) == {"collect_s": 2.5, "train_s": 3.0}
