import sys
from pathlib import Path

import pytest
import torch

# The tests' helper modules (gym_episodes, fault_cases) import by name under --import-mode=importlib.
sys.path.insert(0, str(Path(__file__).parent))
# benchmarks/records.py (the result records) imports by name too, after everything else on the path.
sys.path.append(str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small models on 2 shared cores run fastest (and least noisily) on one torch thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
