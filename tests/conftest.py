"""Shared fixtures. Rendering tests need a Vulkan device; CI installs lavapipe, so they run there too."""

import os

import pytest


@pytest.fixture(scope="session")
def render_available() -> bool:
    from twin.cell import LAVAPIPE_ICD

    return os.path.exists(LAVAPIPE_ICD) or os.path.exists("/dev/nvidia0")
