from __future__ import annotations

import pytest
import torch

from services.common.devices import DeviceError, pick_device


def test_auto_and_cpu() -> None:
    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device(None) == pick_device("auto")
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_says_what_to_use_instead() -> None:
    with pytest.raises(DeviceError, match="no CUDA GPU.*'cpu' or 'auto'"):
        pick_device("cuda")
