"""Test-wide settings: offscreen rendering, two intra-op threads (as on CI), fixed seeds."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)

pytest_plugins = ["fault_table"]  # @pytest.mark.fault tests -> the table in docs/reliability.md


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)
    yield


@pytest.fixture()
def single_thread():
    """Tiny models run much faster (and steadier on a loaded machine) with one intra-op thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
