import pytest

from acot.checkpoints import latest_checkpoint
from acot.cli import main
from acot.data.dataset import DataConfig
from acot.training.train import TrainConfig, train
from tests.data.helpers import write_dataset


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    """A tiny ACoT checkpoint (two cameras, 4-value state and actions) trained for one step."""
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=12)
    main(["stats", "--root", str(root)])
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(data=DataConfig(root=str(root)), out_dir=str(out), steps=1, batch_size=2, save_every=1,
                      device="cpu", tensorboard=False)  # fmt: skip
    train(cfg, progress=False)
    return latest_checkpoint(out)
