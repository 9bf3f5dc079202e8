"""Training on a CUDA GPU, when the machine has one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cvtstream.models import load_model
from cvtstream.training.trainer import TrainConfig, train


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine")
def test_training_steps_run_on_the_gpu(tmp_path: Path, small_fleet: Path) -> None:
    out = tmp_path / "gpu.pth.tar"
    config = TrainConfig(sessions=[small_fleet / "00-base.mcap"], out=out, epochs=1,
                         preset="vlp16", anchors_every=10, max_steps=2, augment={})  # fmt: skip
    done = train(config)
    assert done.device == "cuda" and done.history[0]["loss"] >= 0
    model = load_model(out, precision="fp32")  # the checkpoint is written from the CPU copy
    assert model.metadata["epoch"] == 1 and not model.random_init
