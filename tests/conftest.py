import os

import pytest
import torch

torch.set_num_threads(int(os.environ.get("CLOUDFIT_TEST_THREADS", "2")))


@pytest.fixture
def f64():
    return torch.float64
