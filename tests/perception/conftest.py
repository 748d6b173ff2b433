"""Shared fixtures for the perception tests: a small config, a synthetic batch and a tiny
synthetic dataset in the recorder's format (written once per session)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from perception.config import PerceptionConfig
from perception.dataset import write_synthetic_dataset
from perception.geometry import make_camera_rig


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def small_config() -> PerceptionConfig:
    """Default modules, fewer queries/layers so the tests stay fast."""
    cfg = PerceptionConfig()
    model = dataclasses.replace(cfg.model, num_queries=12, anchor_grid=(4, 3), num_decoder_layers=2,
                                # anchors start at rest so the overfit test has velocity/motion to learn
                                anchor_speed_mps=0.0)
    train = dataclasses.replace(cfg.train, batch_size=2, val_fraction=0.5, checkpoint_every=2, log_every=1,
                                warmup_steps=1)
    return cfg.replace(model=model, train=train)


def make_batch(B: int = 2, T: int = 3, G: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random clip batch with the dataset's keys; objects along +x, ego on a gentle curve."""
    g = torch.Generator().manual_seed(seed)
    intr, extr = make_camera_rig()
    poses = torch.zeros(B, T + 2, 3)
    poses[:, :, 0] = torch.arange(T + 2) * 2.0 - 2.0 * (T + 1)
    poses[1, :, 1] = (torch.arange(T + 2) - (T + 1)).float() ** 2 * 0.05
    boxes = torch.zeros(B, 32, 10)
    boxes[:, :G, 0] = torch.linspace(-30, 30, G)
    boxes[:, :G, 1] = torch.tensor([-4.0, 4.0, 0.0, 8.0][:G] + [0.0] * max(0, G - 4))[:G]
    boxes[:, :G, 2] = 0.75
    boxes[:, :G, 3:6] = torch.tensor([5.0, 2.0, 1.5])
    boxes[:, :G, 7] = 20.0
    mask = torch.zeros(B, 32, dtype=torch.bool)
    mask[:, :G] = True
    t = torch.arange(1, 31) * 0.1
    fut = boxes[:, :, None, :2] + t[None, None, :, None] * torch.tensor([20.0, 0.0])
    return {
        "images": torch.rand(B, T, 6, 3, 64, 128, generator=g),
        "intrinsics": intr.expand(B, T, 6, 3, 3).clone(),
        "extrinsics": extr.expand(B, T, 6, 4, 4).clone(),
        "ego_poses": poses,
        "timestamp": (torch.arange(T).float() - (T - 1)).expand(B, T) * 0.1,
        "boxes": boxes,
        "box_mask": mask,
        "agent_future": fut,
        "agent_future_mask": torch.ones(B, 32, 30, dtype=torch.bool),
    }


@pytest.fixture
def batch() -> dict[str, torch.Tensor]:
    return make_batch()


@pytest.fixture
def batch_factory():
    return make_batch


@pytest.fixture(scope="session")
def synthetic_dir(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic"), episodes=2, frames=8, chunk_frames=3)
