"""PSNR, SSIM and the changed-pixel mask on arrays with known answers; SSIM also
against a direct, loop-by-loop evaluation of Wang et al.'s formula."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.dynamics_server.evaluate import (
    PSNR_CAP_DB,
    changed_mask,
    frame_metrics,
    gaussian_window,
    psnr,
    ssim,
    ssim_map,
    summarize,
    write_examples,
)

C1, C2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2


def test_psnr_known_values() -> None:
    zeros = np.zeros((8, 8, 3), np.uint8)
    assert psnr(zeros, np.full_like(zeros, 255)) == pytest.approx(0.0)
    assert psnr(zeros, zeros + 1) == pytest.approx(20 * math.log10(255))  # MSE 1: 48.13 dB
    assert psnr(zeros, zeros) == PSNR_CAP_DB
    half = zeros.copy()
    half[:4] = 10  # MSE over the top half only is 100
    mask = np.zeros((8, 8), bool)
    mask[:4] = True
    assert psnr(zeros, half, mask) == pytest.approx(10 * math.log10(255**2 / 100))
    assert psnr(zeros, half) == pytest.approx(10 * math.log10(255**2 / 50))
    assert psnr(zeros, half, np.zeros((8, 8), bool)) is None


def test_changed_mask() -> None:
    a = np.full((4, 5, 3), 100, np.uint8)
    b = a.copy()
    b[1, 2, 0] = 117  # one channel by 17 > 16
    b[3, 4] = 116  # 16 is not more than 16
    mask = changed_mask(a, b)
    assert mask.shape == (4, 5) and mask.sum() == 1 and mask[1, 2]
    assert changed_mask(a, b, threshold=15).sum() == 2


def test_ssim_known_values() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (24, 20, 3), dtype=np.uint8)
    assert ssim(x, x) == pytest.approx(1.0)
    a, b = np.full((16, 16, 3), 100, np.uint8), np.full((16, 16, 3), 150, np.uint8)
    # constant images: no variance, SSIM is the luminance term alone
    assert ssim(a, b) == pytest.approx((2 * 100 * 150 + C1) / (100**2 + 150**2 + C1))  # 0.923092
    assert ssim(a, b) == pytest.approx(0.923092, abs=1e-6)
    assert ssim(x, 255 - x) < 0  # anti-correlated
    g = gaussian_window()
    assert g.shape == (11,) and g.sum() == pytest.approx(1.0) and g.argmax() == 5


def _ssim_direct(x: np.ndarray, y: np.ndarray) -> float:
    """Wang et al. evaluated window by window (no filtering tricks)."""
    g = gaussian_window()
    w = np.outer(g, g)
    x, y = x.astype(np.float64), y.astype(np.float64)
    values = []
    for i in range(x.shape[0] - 10):
        for j in range(x.shape[1] - 10):
            per_channel = []
            for c in range(x.shape[2]):
                px, py = x[i:i + 11, j:j + 11, c], y[i:i + 11, j:j + 11, c]
                mx, my = (w * px).sum(), (w * py).sum()
                vx, vy = (w * (px - mx) ** 2).sum(), (w * (py - my) ** 2).sum()
                cov = (w * (px - mx) * (py - my)).sum()
                per_channel.append(((2 * mx * my + C1) * (2 * cov + C2)) / ((mx**2 + my**2 + C1) * (vx + vy + C2)))
            values.append(np.mean(per_channel))
    return float(np.mean(values))


def test_ssim_matches_the_direct_formula() -> None:
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (16, 18, 3), dtype=np.uint8)
    noisy = np.clip(x.astype(int) + rng.normal(0, 25, x.shape), 0, 255).astype(np.uint8)
    assert ssim(x, noisy) == pytest.approx(_ssim_direct(x, noisy), abs=1e-10)
    assert ssim_map(x, noisy).shape == (6, 8)
    with pytest.raises(ValueError, match="smaller than"):
        ssim(x[:8], noisy[:8])


def test_masked_ssim_uses_windows_centred_on_the_mask() -> None:
    rng = np.random.default_rng(2)
    x = rng.integers(0, 256, (20, 20, 3), dtype=np.uint8)
    y = x.copy()
    y[10:, :] = 0
    values = ssim_map(x, y)  # (10, 10): window centres 5..14
    mask = np.zeros((20, 20), bool)
    mask[6, 7] = True
    assert ssim(x, y, mask) == pytest.approx(values[1, 2])
    border = np.zeros((20, 20), bool)
    border[0, 0] = True  # no full window is centred there
    assert ssim(x, y, border) is None


def test_frame_metrics_and_summary(tmp_path) -> None:
    cur = np.full((16, 16, 3), 100, np.uint8)
    true = cur.copy()
    true[4:12, 4:12] = 200
    perfect = frame_metrics(true, true, cur)
    assert perfect["psnr"] == PSNR_CAP_DB and perfect["ssim"] == pytest.approx(1.0)
    assert perfect["changed_pixels"] == 64 and perfect["changed_psnr"] == PSNR_CAP_DB
    baseline = frame_metrics(cur, true, cur)
    assert baseline["changed_psnr"] == pytest.approx(10 * math.log10(255**2 / 100**2))
    still = frame_metrics(cur, cur, cur)
    assert still["changed_pixels"] == 0 and still["changed_psnr"] is None
    rows = [{**perfect, "pixels": 256}, {**still, "pixels": 256}]
    summary = summarize(rows)
    assert summary["states"] == 2 and summary["changed_states"] == 1
    assert summary["changed_psnr"] == PSNR_CAP_DB and summary["changed_pixel_fraction"] == pytest.approx(32 / 256)
    path = write_examples(tmp_path / "docs" / "examples.png", [(cur, "pick up red", true, true)] * 2, thumb=32,
                          title="test")
    from PIL import Image

    with Image.open(path) as im:
        assert im.size[0] > 3 * 32 and im.size[1] > 2 * 32
