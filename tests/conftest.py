import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small models on 2 shared cores run fastest (and least noisily) on one torch thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
