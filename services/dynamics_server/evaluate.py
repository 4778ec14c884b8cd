"""How good are imagined futures: PSNR and SSIM of imagined against simulated next
frames, over the whole image and on the pixels that change, against the "nothing
changes" baseline (predict I_t); chained imagination (each imagined image the input
of the next step) by step; and a picture of examples (current | action | imagined |
true) for the docs.

SSIM is Wang et al. (2004): an 11 x 11 Gaussian window with sigma 1.5, K1 = 0.01,
K2 = 0.03, population (co)variances, on the window positions that fit inside the
image, per RGB channel, then averaged (what scikit-image computes with
``gaussian_weights=True, use_sample_covariance=False, channel_axis=-1``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .data import Transition, chains, read_frame

PSNR_CAP_DB = 60.0  # identical images count as this (an exact copy would be infinite)
CHANGE_THRESHOLD = 16  # a pixel changes when a channel moves by more than this (of 255)
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03


# --------------------------------------------------------------------------- metrics


def _float(image: np.ndarray) -> np.ndarray:
    array = np.asarray(image, dtype=np.float64)
    return array[..., None] if array.ndim == 2 else array


def changed_mask(current: np.ndarray, nxt: np.ndarray, threshold: float = CHANGE_THRESHOLD) -> np.ndarray:
    """``(H, W)`` bool: where any channel of ``nxt`` differs from ``current`` by more than ``threshold``."""
    diff = np.abs(_float(current) - _float(nxt))
    return diff.max(axis=-1) > threshold


def psnr(pred: np.ndarray, true: np.ndarray, mask: np.ndarray | None = None, data_range: float = 255.0,
         cap_db: float = PSNR_CAP_DB) -> float | None:
    """Peak signal-to-noise ratio in dB (over ``mask`` pixels when given; ``None``
    for an empty mask), at most ``cap_db``."""
    err = (_float(pred) - _float(true)) ** 2
    if mask is not None:
        if not mask.any():
            return None
        err = err[mask]
    mse = float(err.mean())
    if mse <= 0:
        return cap_db
    return min(cap_db, 10.0 * math.log10(data_range**2 / mse))


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _filter(array: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Separable Gaussian filter of ``(H, W, C)``, valid positions only."""
    n = len(g)
    rows = np.lib.stride_tricks.sliding_window_view(array, n, axis=0) @ g  # (H-n+1, W, C)
    return np.lib.stride_tricks.sliding_window_view(rows, n, axis=1) @ g  # (H-n+1, W-n+1, C)


def ssim_map(a: np.ndarray, b: np.ndarray, data_range: float = 255.0, window: int = SSIM_WINDOW,
             sigma: float = SSIM_SIGMA) -> np.ndarray:
    """Per-pixel SSIM (mean over channels), ``(H - window + 1, W - window + 1)``:
    entry (i, j) is the window centred at pixel (i + window // 2, j + window // 2)."""
    x, y = _float(a), _float(b)
    if x.shape != y.shape:
        raise ValueError(f"images differ in shape: {x.shape} vs {y.shape}")
    if min(x.shape[:2]) < window:
        raise ValueError(f"images of {x.shape[1]}x{x.shape[0]} are smaller than the {window}x{window} SSIM window")
    g = gaussian_window(window, sigma)
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    mx, my = _filter(x, g), _filter(y, g)
    vx = _filter(x * x, g) - mx * mx
    vy = _filter(y * y, g) - my * my
    cov = _filter(x * y, g) - mx * my
    s = ((2 * mx * my + c1) * (2 * cov + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean(axis=-1)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 255.0) -> float | None:
    """Mean SSIM; over the windows centred on ``mask`` pixels when given (``None``
    when none of them is far enough from the border to have a full window)."""
    values = ssim_map(a, b, data_range)
    if mask is None:
        return float(values.mean())
    half = SSIM_WINDOW // 2
    inner = np.asarray(mask, dtype=bool)[half: half + values.shape[0], half: half + values.shape[1]]
    return float(values[inner].mean()) if inner.any() else None


def frame_metrics(pred: np.ndarray, true: np.ndarray, current: np.ndarray,
                  threshold: float = CHANGE_THRESHOLD) -> dict:
    """PSNR/SSIM of ``pred`` against ``true``, overall and on the pixels where
    ``true`` differs from ``current``; ``changed_pixels`` counts them."""
    mask = changed_mask(current, true, threshold)
    return {"psnr": psnr(pred, true), "ssim": ssim(pred, true), "changed_psnr": psnr(pred, true, mask),
            "changed_ssim": ssim(pred, true, mask), "changed_pixels": int(mask.sum())}


def summarize(rows: Sequence[dict]) -> dict:
    """Means of per-frame metrics; the changed-pixel ones over the frames where something changed."""
    def mean(key: str) -> float | None:
        values = [r[key] for r in rows if r.get(key) is not None]
        return round(float(np.mean(values)), 4) if values else None

    changed = [r for r in rows if r["changed_pixels"] > 0]
    return {"states": len(rows), "psnr": mean("psnr"), "ssim": mean("ssim"),
            "changed_states": len(changed), "changed_psnr": mean("changed_psnr"),
            "changed_ssim": mean("changed_ssim"),
            "changed_pixel_fraction": round(float(np.mean([r["changed_pixels"] for r in rows])) /
                                            max(1, rows[0]["pixels"]), 5) if rows else None}


# --------------------------------------------------------------------------- evaluation


def _steps(model, num_inference_steps: int | None) -> int:
    return int(num_inference_steps or model.sampling.num_inference_steps)


def evaluate_transitions(model, transitions: Sequence[Transition], num_inference_steps: int | None = None,
                         seed: int = 0, batch_size: int = 8, threshold: float = CHANGE_THRESHOLD,
                         progress: bool = True, keep: int = 0) -> dict:
    """One imagined step per transition, against the simulated next frame and the
    "nothing changes" baseline. ``keep``: also return the first ``keep`` examples
    (``examples``: current, action, imagined, true) for a picture."""
    steps = _steps(model, num_inference_steps)
    imagined_rows, baseline_rows, examples = [], [], []
    bar = tqdm(range(0, len(transitions), batch_size), desc="eval-dynamics", unit="batch", disable=not progress)
    for start in bar:
        chunk = transitions[start: start + batch_size]
        current = [read_frame(t.path("image")) for t in chunk]
        true = [read_frame(t.path("next_image")) for t in chunk]
        seeds = [seed + start + i for i in range(len(chunk))]
        imagined = model.imagine(current, [t.action for t in chunk], steps, seeds)
        for tr, cur, im, nxt in zip(chunk, current, imagined, true, strict=True):
            pixels = cur.shape[0] * cur.shape[1]
            imagined_rows.append({**frame_metrics(im, nxt, cur, threshold), "pixels": pixels})
            baseline_rows.append({**frame_metrics(cur, nxt, cur, threshold), "pixels": pixels})
            if len(examples) < keep:
                examples.append((cur, tr.action, im, nxt))
    out = {"num_inference_steps": steps, "threshold": threshold, "imagined": summarize(imagined_rows),
           "baseline_nothing_changes": summarize(baseline_rows)}
    if keep:
        out["examples"] = examples
    return out


def evaluate_chains(model, runs: Sequence[Sequence[Transition]], num_inference_steps: int | None = None,
                    seed: int = 0, batch_size: int = 8, threshold: float = CHANGE_THRESHOLD,
                    progress: bool = True) -> list[dict]:
    """Chained imagination: from the real I_t, imagine with a_t, then imagine from
    the imagined image with a_{t+1}, ...; quality at each step k against the real
    I_{t+k}, beside the baseline I_t."""
    if not runs:
        return []
    steps = _steps(model, num_inference_steps)
    length = min(len(r) for r in runs)
    by_step: list[tuple[list[dict], list[dict]]] = [([], []) for _ in range(length)]
    bar = tqdm(range(0, len(runs), batch_size), desc="eval-dynamics chains", unit="batch", disable=not progress)
    for start in bar:
        chunk = runs[start: start + batch_size]
        first = [read_frame(run[0].path("image")) for run in chunk]
        now = first
        for k in range(length):
            seeds = [seed + 1000 * (start + i) + k for i in range(len(chunk))]
            now = model.imagine(now, [run[k].action for run in chunk], steps, seeds)
            for run, origin, im in zip(chunk, first, now, strict=True):
                true = read_frame(run[k].path("next_image"))
                prev = read_frame(run[k].path("image"))
                pixels = true.shape[0] * true.shape[1]
                by_step[k][0].append({**frame_metrics(im, true, prev, threshold), "pixels": pixels})
                by_step[k][1].append({**frame_metrics(origin, true, prev, threshold), "pixels": pixels})
    return [{"step": k + 1, "imagined": summarize(im), "baseline_first_frame": summarize(base)}
            for k, (im, base) in enumerate(by_step)]


def sample(items: Sequence, n: int, seed: int = 0) -> list:
    """``n`` items spread over the list (a seeded sample, in list order)."""
    if n <= 0 or n >= len(items):
        return list(items)
    keep = np.sort(np.random.default_rng(seed).choice(len(items), n, replace=False))
    return [items[i] for i in keep]


def evaluate_checkpoint(model, transitions: Sequence[Transition], states: int, chain: int = 0,
                        num_inference_steps: int | None = None, seed: int = 0, threshold: float = CHANGE_THRESHOLD,
                        progress: bool = True, keep: int = 0) -> dict:
    """``states`` sampled transitions one step each; with ``chain`` > 1, also
    ``states`` runs of ``chain`` consecutive transitions of one episode."""
    chosen = sample(transitions, states, seed)
    result = evaluate_transitions(model, chosen, num_inference_steps, seed, threshold=threshold,
                                  progress=progress, keep=keep)
    result["model_version"] = model.model_version
    result["p_values"] = sorted({t.p for t in chosen})
    if chain > 1:
        runs = sample(chains(transitions, chain), states, seed)
        result["chain"] = {"length": chain, "runs": len(runs),
                           "by_step": evaluate_chains(model, runs, num_inference_steps, seed, threshold=threshold,
                                                      progress=progress)}
    return result


# --------------------------------------------------------------------------- picture


def write_examples(path: str | Path, examples: Sequence[tuple[np.ndarray, str, np.ndarray, np.ndarray]],
                   thumb: int = 160, title: str | None = None) -> Path:
    """A PNG with one row per example: current | action | imagined | true."""
    from PIL import Image, ImageDraw

    from services.common.images import image_to_png_bytes

    pad, header, text_w = 6, 18, 120
    columns = ("current", "action", "imagined", "true")
    widths = (thumb, text_w, thumb, thumb)
    width = pad + sum(w + pad for w in widths)
    top = pad + (header if title else 0) + header
    height = top + len(examples) * (thumb + pad) + pad
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((pad, pad), title, fill=(0, 0, 0))
    x = pad
    for name, w in zip(columns, widths, strict=True):
        draw.text((x, top - header + 2), name, fill=(0, 0, 0))
        x += w + pad
    for row, (current, action, imagined, true) in enumerate(examples):
        y = top + row * (thumb + pad)
        x = pad
        for name, w in zip(columns, widths, strict=True):
            if name == "action":
                draw.text((x + 4, y + thumb // 2 - 6), action, fill=(0, 0, 0))
            else:
                image = {"current": current, "imagined": imagined, "true": true}[name]
                tile = Image.fromarray(np.asarray(image, dtype=np.uint8)).resize((thumb, thumb),
                                                                                 Image.Resampling.BICUBIC)
                canvas.paste(tile, (x, y))
                if name == "imagined":
                    draw.rectangle([x - 2, y - 2, x + thumb + 1, y + thumb + 1], outline=(220, 0, 0), width=2)
            x += w + pad
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(image_to_png_bytes(np.asarray(canvas)))
    return path


__all__ = [
    "CHANGE_THRESHOLD",
    "PSNR_CAP_DB",
    "changed_mask",
    "evaluate_chains",
    "evaluate_checkpoint",
    "evaluate_transitions",
    "frame_metrics",
    "gaussian_window",
    "psnr",
    "sample",
    "ssim",
    "ssim_map",
    "summarize",
    "write_examples",
]
