"""Fixtures shared by the test modules."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """Torch on one thread, as ``kth bench sweep --threads 1`` and the agent nodes: two OpenMP threads on a loaded
    2-core machine run many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
