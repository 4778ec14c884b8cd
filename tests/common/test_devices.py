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


def test_the_two_models_load_side_by_side_in_threads() -> None:
    """Loading patches torch process-wide (meta-device init); without the shared lock
    one of two concurrent loads got meta tensors."""
    import threading
    from pathlib import Path

    from services.dynamics_server.service import load_model
    from services.vlm_server.service import load_policy

    models = Path(__file__).resolve().parents[2] / "models"
    errors: list[str] = []

    def attempt(load, path) -> None:
        try:
            load(path)
        except Exception as exc:
            errors.append(f"{path.name}: {exc}")

    torch.set_num_threads(1)
    for _ in range(4):
        threads = [threading.Thread(target=attempt, args=(load_model, models / "dynamics-default")),
                   threading.Thread(target=attempt, args=(load_policy, models / "vlm-default"))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert not errors, errors
