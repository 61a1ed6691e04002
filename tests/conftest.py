"""Shared pytest fixtures: Warp devices, the shared real data folder, temporary outputs."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
import warp as wp

if hasattr(wp.config, "log_level"):
    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines in test output
else:  # Warp < 1.20
    wp.config.quiet = True
wp.init()

#: Devices every device-parametrised test runs on: the CPU always, the first CUDA device when present.
DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])

#: ../shared/data beside the checkout (real scenes; tests skip when absent). Override with WARPCAGE_DATA.
SHARED_DATA = pathlib.Path(
    os.environ.get("WARPCAGE_DATA", pathlib.Path(__file__).resolve().parents[2] / "shared" / "data")
)


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """A Warp device name; tests taking it run once per available device."""
    return request.param


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded random generator, so every test is reproducible."""
    return np.random.default_rng(1234)


def shared_file(name: str) -> pathlib.Path:
    """Path of a file in ../shared/data, skipping the calling test when it is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"{path} is not present")
    return path
