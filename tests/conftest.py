import os
import sys

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(__file__))  # test helpers such as pad_rig


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread for a module, as the RL commands use (torch's pool stalls on busy cores)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
