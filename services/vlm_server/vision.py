"""The embedded default's vision tower: colour slots.

A ViT that starts from nothing cannot see these frames at our data scale: at 224 px
a piece on the table covers about 218 pixels, less than one 16 px patch of the
112 px input the first default used (docs/vlm.md). The scene gives a prior that a
web-scale encoder would have to learn: every piece has one colour of a fixed
palette, and the prompt names the colours. So this tower

1. classifies every pixel at full resolution into the palette's colours plus the
   scene's other surfaces (table, fixture, gripper) with a small per-pixel network
   (learned; :func:`pretrain_pixel_classifier` starts it from the scene's palette
   under its lights),
2. pools, per class, the soft mask's moments (area, centre, spread, extent, with
   Fourier features so positions compare precisely), a coarse occupancy grid and
   the mask-weighted features of a small convolutional network (shape, shading,
   the gripper around a held piece),
3. turns each class into one token (a learned slot embedding tells which colour it
   is), adds a few global tokens from the feature map, and lets the tokens attend
   to each other in a few transformer layers (which piece lies on which).

The output is ``num_tokens`` tokens per image (``NUM_CLASSES`` slots plus
``global_tokens``); the LLaVA processor makes the same number of ``<image>``
placeholders from ``patch_size`` = ``image_size / 4`` (16 tokens in a 4 x 4 "grid").
Registered with transformers' Auto classes, so ``LlavaForConditionalGeneration``
builds and loads it from ``config.json`` like any vision tower.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Sequence
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn
from transformers import AutoConfig, AutoModel, PretrainedConfig, PreTrainedModel
from transformers.modeling_outputs import BaseModelOutputWithPooling

from services.common.actions import COLORS
from services.sim_worker.assembly.generator import FOOTPRINT_RANGE, VOXEL_SIZE
from services.sim_worker.assembly.scene import (
    BOARD_CENTER,
    CAMERA_FOVY,
    CAMERA_POS,
    FIXTURE_RGB,
    RGB,
    TABLE_RGB,
    camera_xyaxes,
)

MODEL_TYPE = "reflectvlm_color_slots"
GRIPPER_RGB = (0.30, 0.30, 0.33)  # the gripper's visual geoms (scene.py): 0.25-0.35 grey
SURFACES = ("table", "fixture", "gripper")
CLASS_NAMES: tuple[str, ...] = (*COLORS, *SURFACES)
NUM_CLASSES = len(CLASS_NAMES)
CLASS_RGB: tuple[tuple[float, float, float], ...] = (
    *(RGB[c] for c in COLORS), TABLE_RGB, FIXTURE_RGB, GRIPPER_RGB)
TOKEN_CACHE_ENTRIES = 64  # images whose tokens an eval-mode tower keeps (an episode's goal frame recurs every step)
TOKEN_CHUNK = 8  # images a cached read computes at once (8: 30 ms an image on 2 cores, 40 at once: 50-60)
FROZEN_TOKEN_CACHE_ENTRIES = 250_000  # a frozen tower's, in training: 16 x 128 floats (8 KB) an image, 2 GB at most
FROZEN_CACHE_TOWERS = 2  # frozen towers' caches a process keeps (a DAgger run trains a new copy of one each round)
_FROZEN_CACHES: dict[str, OrderedDict] = {}  # weights fingerprint -> tokens by image, shared by copies of a tower
TOKEN_GRID = 4  # the processor counts (image_size / patch_size) ** 2 placeholders per image
MOMENTS = 8  # log area, centre x/y, spread x/y, covariance, top and bottom extent
FOURIER_BANDS = 4
TOP_SCALE = 4.0  # voxels: the height reader regresses tops in these units (about their spread)
TOP_FEATURE_SCALE = 8.0  # voxels: tops enter the slot features divided by this (a tall goal is ~10)
HEIGHT_FEATURES = 2 + 2 * FOURIER_BANDS  # present, top, Fourier features of the top
# The board-concepts tower's bottleneck, per colour slot: what a planner needs of a
# frame, each in [0, 1] (perception.true_concepts gives the true values).
# present: the colour is one of this board's pieces (a mask's area cannot tell: an
# absent colour's class takes up to 2000 pixels of the table and board in 10 % of the
# held-out frames); the rest are the piece facts. All read by the concept head.
CONCEPT_FACTS = ("present", "at_goal", "held", "upright", "misplaced")
# "after red": red must go in before this piece (the goal's must-precede relation, its
# transitive closure), read by the pair reader in a frame that shows the goal (every
# piece read in its place, none held) and zero in every other frame
RELATIONS = tuple(f"after {c}" for c in COLORS)
CONCEPTS = (*CONCEPT_FACTS, "top", "top_read", *RELATIONS)  # top: read in the board's window / CONCEPT_TOP_RANGE
CONCEPT_TOP_RANGE = 16.0  # voxels (a tall goal is about 10)
# what can be taken from the true concepts while the rest is read (ColorSlotVisionModel.forcing)
ORACLE_READINGS = (*CONCEPT_FACTS, "top", "relations")


# the tower's window readers that can read a case mirrored too (config mirrored_readers),
# by name, and the module that is each; the placed-top reader cannot: its x coordinate
# input does not mirror with the pixels
MIRRORABLE_MODULES = {"heights": "height_reader", "relations": "pair_reader", "upright": "upright_reader"}
MIRRORABLE_READERS = tuple(MIRRORABLE_MODULES)


class ColorSlotVisionConfig(PretrainedConfig):
    model_type = MODEL_TYPE

    def __init__(self, image_size: int = 112, hidden_size: int = 128, num_hidden_layers: int = 2,
                 num_attention_heads: int = 4, conv_channels: int = 16, pixel_hidden: int = 16,
                 occupancy_grid: int = 8, global_tokens: int = 4, mask_pool: int = 1, shade_bins: int = 0,
                 board_box: Sequence[float] | None = None, pair_distances: Sequence[int] = (),
                 pair_shade_bins: int = 4, height_channels: int = 0, height_min_area: float = 2.0,
                 concept_hidden: int = 0, presence_threshold: float = 0.5, upright_channels: int = 0,
                 upright_crop: int = 48, consistent_relations: bool = False, placed_top_channels: int = 0,
                 placed_top_extra_stages: int = 0, mirrored_readers: Sequence[str] = (), **kwargs) -> None:
        super().__init__(**kwargs)
        if image_size % (TOKEN_GRID * 4):
            raise ValueError(f"image_size must be a multiple of {TOKEN_GRID * 4}, got {image_size}")
        if NUM_CLASSES + global_tokens != TOKEN_GRID * TOKEN_GRID:
            raise ValueError(f"global_tokens must be {TOKEN_GRID * TOKEN_GRID - NUM_CLASSES} "
                             f"({TOKEN_GRID}x{TOKEN_GRID} tokens minus {NUM_CLASSES} colour slots), "
                             f"got {global_tokens}")
        self.image_size = image_size
        self.hidden_size = hidden_size
        self.num_hidden_layers = num_hidden_layers
        self.num_attention_heads = num_attention_heads
        self.conv_channels = conv_channels
        self.pixel_hidden = pixel_hidden
        self.occupancy_grid = occupancy_grid
        self.global_tokens = global_tokens
        self.mask_pool = mask_pool  # masks at image_size / mask_pool (1: every input pixel)
        # per class, a histogram of its pixels' brightness: a face's shade tells its slope,
        # so the share of top and side faces tells whether a piece lies on its side
        self.shade_bins = shade_bins
        # (x0, y0, x1, y1) in [0, 1]: the frame's window on the board (it sits still in the
        # fixed camera's view); per class, the same statistics again inside it, where a
        # piece covers 4x the share of the window it covers of the frame
        if board_box is not None and not (len(board_box) == 4 and 0 <= board_box[0] < board_box[2] <= 1
                                          and 0 <= board_box[1] < board_box[3] <= 1):
            raise ValueError(f"board_box must be (x0, y0, x1, y1) with 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1, "
                             f"got {board_box}")
        self.board_box = list(board_box) if board_box is not None else None
        # in the board's window, per class and shade, which class lies next to it at these
        # distances in each of the four directions (pair_statistics): which piece covers
        # which, and so which went in before which
        if pair_distances and board_box is None:
            raise ValueError("pair_distances needs board_box: the pair statistics are taken in the board's window")
        if any(int(d) < 1 for d in pair_distances) or pair_shade_bins < 1:
            raise ValueError(f"pair_distances must be positive pixel distances and pair_shade_bins >= 1, "
                             f"got {list(pair_distances)} and {pair_shade_bins}")
        self.pair_distances = [int(d) for d in pair_distances]
        self.pair_shade_bins = pair_shade_bins
        # in the board's window, per colour present (soft mask area >= height_min_area
        # pixels), its top above the base as a small CNN over the window and that
        # colour's mask reads it (HeightReader; 0: none). In the goal frame these tops
        # order the goal: on related pieces the lower top goes in first
        if height_channels and board_box is None:
            raise ValueError("height_channels needs board_box: the tops are read in the board's window")
        if height_channels < 0 or height_min_area <= 0:
            raise ValueError(f"height_channels must be >= 0 and height_min_area > 0, "
                             f"got {height_channels} and {height_min_area}")
        self.height_channels = int(height_channels)
        self.height_min_area = float(height_min_area)
        # > 0: the tokens are made from CONCEPTS alone (a concept bottleneck): the slot
        # tokens above are read into each colour's facts, which with its read top are
        # embedded and mixed again at this width; so the language model can be trained
        # on the true concepts (ColorSlotVisionModel.forcing) and run on the read ones
        if concept_hidden and not height_channels:
            raise ValueError("concept_hidden needs height_channels: the concepts carry the tops the reader reads")
        if concept_hidden < 0 or (concept_hidden and concept_hidden != hidden_size):
            raise ValueError(f"concept_hidden must be 0 or the tower's hidden_size {hidden_size} (the tokens' width), "
                             f"got {concept_hidden}")
        self.concept_hidden = int(concept_hidden)
        # the concept head's presence above which a colour's row is read (below: a row of
        # zeros); lower finds more hidden pieces and sees more colours that are not there
        if not 0 < presence_threshold < 1:
            raise ValueError(f"presence_threshold must be in (0, 1), got {presence_threshold}")
        self.presence_threshold = float(presence_threshold)
        # > 0: whether a piece off its goal stands upright is read by a small CNN over a
        # crop of the frame around it at full resolution and its mask (UprightReader)
        # instead of the concept head (a lying piece held in the gripper is 9x27 pixels
        # against 18x43 upright at 224: the slot token's moments blur it)
        if upright_channels and not concept_hidden:
            raise ValueError("upright_channels needs concept_hidden: the reader reads the concepts' upright")
        if upright_channels < 0 or upright_crop < 16 or upright_crop % 4:
            raise ValueError(f"upright_channels must be >= 0 and upright_crop a multiple of 4 from 16, "
                             f"got {upright_channels} and {upright_crop}")
        self.upright_channels = int(upright_channels)
        self.upright_crop = int(upright_crop)
        # the pair reader's guesses made consistent (consistent_relations below): off by
        # default, so a checkpoint reads as it was trained
        self.consistent_relations = bool(consistent_relations)
        # > 0: the concepts' "top" of a colour read in its place is read by a second height
        # reader trained on the pieces in their place in current frames and goals
        # (``reflectvlm pretrain-placed-tops``). The first reader, trained on goals alone,
        # still feeds the slot tokens, so every other concept reads as before
        if placed_top_channels and not concept_hidden:
            raise ValueError("placed_top_channels needs concept_hidden: the reader reads the concepts' top")
        if placed_top_channels < 0 or placed_top_extra_stages < 0:
            raise ValueError(f"placed_top_channels and placed_top_extra_stages must be >= 0, got "
                             f"{placed_top_channels} and {placed_top_extra_stages}")
        self.placed_top_channels = int(placed_top_channels)
        self.placed_top_extra_stages = int(placed_top_extra_stages)  # PlacedTopReader's
        # the readers named here read each case twice, as it is and mirrored left-right,
        # and take the mean (of the tops in voxels, of the logits): a second look for
        # free, since every reader was trained on random mirrors (heights.train_reader_epochs)
        self.mirrored_readers = checked_mirrored_readers(mirrored_readers, self)

    @property
    def patch_size(self) -> int:
        return self.image_size // TOKEN_GRID

    @property
    def num_tokens(self) -> int:
        return NUM_CLASSES + self.global_tokens


def checked_mirrored_readers(names: Sequence[str], config: ColorSlotVisionConfig) -> list[str]:
    """``names`` as the config keeps them (sorted, once each), if each is a mirrorable
    reader that ``config``'s tower has; a ValueError saying which is not otherwise."""
    unknown = sorted(set(names) - set(MIRRORABLE_READERS))
    if unknown:
        raise ValueError(f"mirrored_readers must be among {', '.join(MIRRORABLE_READERS)}, got "
                         f"{', '.join(map(str, unknown))}")
    names = sorted(set(names))
    has = {"heights": config.height_channels, "relations": config.concept_hidden,
           "upright": config.upright_channels}
    missing = [name for name in names if not has[name]]
    if missing:
        raise ValueError(f"mirrored_readers names readers this tower does not have: {', '.join(missing)} "
                         f"(heights needs height_channels, relations concept_hidden, upright upright_channels)")
    return names


def lacks_concepts(tower) -> str:
    """'' for a board-concepts tower; for an error message otherwise, what it is instead
    (its class, "without concepts" for a colour-slot tower that has none)."""
    if isinstance(tower, ColorSlotVisionModel) and tower.config.concept_hidden:
        return ""
    return type(tower).__name__ + (" without concepts" if isinstance(tower, ColorSlotVisionModel) else "")


BOARD_STACK_HEIGHT = 0.12  # metres: the highest a board with its pieces in stands (generator's headroom)


def board_window(margin: float = 0.03) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) in [0, 1] of the frame: where the largest board and the tallest
    stack on it can appear in the fixed observer camera's view, plus ``margin``."""
    axes = camera_xyaxes()
    right, up = axes[:3], axes[3:]
    forward = np.cross(up, right)
    focal = 0.5 / math.tan(math.radians(CAMERA_FOVY / 2))  # in frame heights
    half = FOOTPRINT_RANGE[1] * VOXEL_SIZE / 2
    xs, ys = [], []
    for dx in (-half, half):
        for dy in (-half, half):
            for z in (0.0, BOARD_STACK_HEIGHT):
                d = np.array([BOARD_CENTER[0] + dx, BOARD_CENTER[1] + dy, z]) - CAMERA_POS
                depth = d @ forward
                xs.append(0.5 + focal * (d @ right) / depth)
                ys.append(0.5 - focal * (d @ up) / depth)
    return (float(max(0.0, min(xs) - margin)), float(max(0.0, min(ys) - margin)),
            float(min(1.0, max(xs) + margin)), float(min(1.0, max(ys) + margin)))


def pixel_features(pixels: torch.Tensor) -> torch.Tensor:
    """[B, 3, H, W] RGB in [0, 1] -> [B, 7, H, W]: RGB, chromaticity (invariant to
    the shading of a face) and brightness."""
    brightness = pixels.sum(1, keepdim=True)
    chroma = pixels / (brightness + 0.05)
    return torch.cat([pixels, chroma, brightness / 3], 1)


class PixelClassifier(nn.Module):
    """Per-pixel class logits (1x1 convolutions: no neighbourhood, full resolution)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(7, hidden, 1), nn.GELU(), nn.Conv2d(hidden, NUM_CLASSES, 1))

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return _float32(self.net, pixel_features(pixels.float()))


def _float32(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Run conv/activation layers in float32 whatever dtype their weights were loaded
    in: the masks and moments decide where a piece is, and bfloat16 moves them."""
    for layer in layers:
        if isinstance(layer, nn.Conv2d) and layer.kernel_size == (1, 1):
            # a 1x1 convolution is a matrix product over channels (no oneDNN primitive to set up)
            x = torch.einsum("oc,bchw->bohw", layer.weight.float()[:, :, 0, 0], x)
            if layer.bias is not None:
                x = x + layer.bias.float().view(1, -1, 1, 1)
        elif isinstance(layer, nn.Conv2d):
            bias = None if layer.bias is None else layer.bias.float()
            x = nn.functional.conv2d(x, layer.weight.float(), bias, layer.stride, layer.padding)
        else:
            x = layer(x)
    return x


def fourier(values: torch.Tensor, bands: int = FOURIER_BANDS) -> torch.Tensor:
    """[..., k] in about [-1, 1] -> [..., k * 2 * bands]."""
    freqs = (2.0 ** torch.arange(bands, device=values.device, dtype=values.dtype)) * math.pi
    angles = values.unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], -1).flatten(-2)


def class_statistics(masks: torch.Tensor, pixels: torch.Tensor, occupancy: torch.Tensor, shade_bins: int = 0
                     ) -> torch.Tensor:
    """Per class of soft ``masks`` [B, K, H, W] over ``pixels`` [B, 3, H, W]: moments
    (log area, centre, spread, covariance, vertical extent), their Fourier features,
    the ``occupancy`` grid [B, K, g, g] (covered fraction per cell), the histogram of
    the class's brightness in ``shade_bins`` bins (when > 0), and last the mean
    colour: [B, K, F]. Moments come from the masks' row and column sums (no
    [B, K, H, W] products)."""
    b, k, h, w = masks.shape
    ys = torch.linspace(-1, 1, h, device=pixels.device, dtype=pixels.dtype)
    xs = torch.linspace(-1, 1, w, device=pixels.device, dtype=pixels.dtype)
    rows, cols = masks.sum(3), masks.sum(2)  # [B, K, H], [B, K, W]
    mass = rows.sum(2) + 1e-3  # [B, K] pixels
    cy, cx = (rows @ ys) / mass, (cols @ xs) / mass
    sy = ((rows @ (ys * ys)) / mass - cy * cy).clamp(min=1e-6).sqrt()
    sx = ((cols @ (xs * xs)) / mass - cx * cx).clamp(min=1e-6).sqrt()
    exy = ((masks @ xs) @ ys) / mass  # sum of x * y over the mask, without the full product
    sxy = (exy - cx * cy) / (sx * sy)
    cumulative = (rows / mass[..., None]).cumsum(2)  # where the class starts and ends vertically
    top = (cumulative < 0.1).to(pixels.dtype).mean(2) * 2 - 1
    bottom = (cumulative < 0.9).to(pixels.dtype).mean(2) * 2 - 1
    log_area = torch.log(mass / (h * w))
    moments = torch.stack([log_area / 5, cx, cy, sx, sy, sxy, top, bottom], -1)
    positions = fourier(torch.stack([cx, cy, sx, sy, top, bottom], -1))
    flat = masks.flatten(2) / mass[..., None]  # [B, K, HW], each class sums to 1
    parts = [moments, positions, occupancy.flatten(2) * 4]
    if shade_bins > 0:
        parts.append(flat @ shade_weights(pixels, shade_bins).flatten(2).transpose(1, 2) * 4)  # [B, K, bins]
    parts.append(flat @ pixels.flatten(2).transpose(1, 2))  # mean colour
    return torch.cat(parts, -1)


def shade_weights(pixels: torch.Tensor, bins: int) -> torch.Tensor:
    """[B, 3, H, W] -> [B, bins, H, W]: each pixel's brightness spread over ``bins``
    triangular bins (they sum to 1 per pixel)."""
    brightness = pixels.mean(1, keepdim=True)
    if bins == 1:
        return torch.ones_like(brightness)
    centres = torch.linspace(0, 1, bins, device=pixels.device, dtype=pixels.dtype).view(1, -1, 1, 1)
    return (1 - (brightness - centres).abs() * (bins - 1)).clamp(min=0)


def pair_offsets(distances: Sequence[int]) -> list[tuple[int, int]]:
    """(dy, dx) per distance: up, down, left, right."""
    return [(dy, dx) for d in distances for dy, dx in ((-d, 0), (d, 0), (0, -d), (0, d))]


def pair_statistics(masks: torch.Tensor, pixels: torch.Tensor, distances: Sequence[int], shade_bins: int
                    ) -> torch.Tensor:
    """Directional co-occurrence of soft ``masks`` [B, K, H, W]: for class a, each shade
    bin of a's pixels, class b and offset (dy, dx) of :func:`pair_offsets`, the share
    of a's pixels whose neighbour at that offset is b: [B, K, bins * K * offsets].
    Where a piece rests on another, its lit top face borders the lower piece on the far
    side and its shaded front face on the near side; the shade split keeps that
    asymmetry, which says which of two colours is on top."""
    b, k, h, w = masks.shape
    shaded = (masks[:, :, None] * shade_weights(pixels, shade_bins)[:, None]).flatten(1, 2)  # [B, K*bins, H, W]
    parts = []
    for dy, dx in pair_offsets(distances):
        source = shaded[:, :, max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)]
        neighbour = masks[:, :, max(0, dy):h + min(0, dy), max(0, dx):w + min(0, dx)]
        parts.append(source.flatten(2) @ neighbour.flatten(2).transpose(1, 2))  # [B, K*bins, K]
    counts = torch.stack(parts, -1).view(b, k, shade_bins * k * len(parts))
    return counts / (masks.flatten(2).sum(2)[..., None] + 1e-3) * 4


class _MaskedWindowReader(nn.Module):
    """A small CNN over the board's window (RGB) and one or more soft masks, conditioned
    on the masks from the first layer: [N, 3 + masks, h, w] -> [N]."""

    def __init__(self, channels: int, masks: int, extra_stages: int = 0) -> None:
        super().__init__()
        c = channels
        # extra_stages: more (conv, pool) stages before the last conv, each doubling the
        # receptive field (three stages see about 18 pixels, two voxels of height)
        extra = [layer for k in range(extra_stages)
                 for layer in (nn.Conv2d(c * 4 // 3 if k == 0 else 2 * c, 2 * c, 3, padding=1), nn.GELU(),
                               nn.MaxPool2d(2))]
        self.net = nn.Sequential(
            nn.Conv2d(3 + masks, c, 3, padding=1), nn.GELU(), nn.MaxPool2d(2),
            nn.Conv2d(c, c * 4 // 3, 3, padding=1), nn.GELU(), nn.MaxPool2d(2), *extra,
            nn.Conv2d(2 * c if extra_stages else c * 4 // 3, 2 * c, 3, padding=1), nn.GELU(),
            nn.AdaptiveMaxPool2d(1), nn.Flatten(), nn.Linear(2 * c, 64), nn.GELU(), nn.Linear(64, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.net[0].weight
        return self.net(x.to(weight.dtype))[:, 0].float()

    def restart(self) -> None:
        """Back to PyTorch's default start (the tower's own init is for its other
        layers; scripts/probe_goal_view.py measured the reader from this one)."""
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                module.reset_parameters()


class HeightReader(_MaskedWindowReader):
    """One piece's top above the base, in voxels, from the board's window (RGB) and
    that piece's soft mask: [N, 4, h, w] -> [N]. Conditioned on the mask from the
    first layer, so it can compare the piece's upper edge with what lies around it
    (scripts/probe_goal_view.py measured this design: 90 % of related pairs ordered
    from 2400 boards)."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, masks=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x) * TOP_SCALE


class PlacedTopReader(_MaskedWindowReader):
    """The top in voxels of a piece in its place, in a current frame or a goal, from the
    board's window (RGB) and that piece's soft mask: [N, 4, h, w] -> [N]. The height reader's design
    with two more input channels, the window's x and y (in [0, 1]), since the max-pooled
    features lose where in the window they were: under the fixed oblique camera a top
    edge's height in voxels depends on how far up the window it is. Starts as a copy of a
    height reader (:meth:`copy_height_reader`, the coordinates' weights at zero)."""

    COORDINATES = 2

    def __init__(self, channels: int, extra_stages: int = 0) -> None:
        super().__init__(channels, masks=1 + self.COORDINATES, extra_stages=extra_stages)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        ys = torch.linspace(0, 1, h, dtype=x.dtype, device=x.device)[:, None].expand(h, w)
        xs = torch.linspace(0, 1, w, dtype=x.dtype, device=x.device)[None, :].expand(h, w)
        coordinates = torch.stack([xs, ys])[None].expand(n, -1, -1, -1)
        return super().forward(torch.cat([x, coordinates], 1)) * TOP_SCALE

    def copy_height_reader(self, reader: HeightReader) -> None:
        """Take ``reader``'s weights (of the same width); the coordinates start unused."""
        weights = dict(reader.state_dict())
        first = weights["net.0.weight"]
        weights["net.0.weight"] = torch.cat([first, first.new_zeros(first.shape[0], self.COORDINATES,
                                                                    *first.shape[2:])], 1)
        self.load_state_dict(weights)


class PairReader(_MaskedWindowReader):
    """Whether one piece must go in before another, from the goal's board window (RGB)
    and the two pieces' soft masks: [N, 5, h, w] -> [N] logits. The height reader's
    design with a second mask: it sees where the two pieces meet and which covers
    which."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, masks=2)


class UprightReader(_MaskedWindowReader):
    """Whether a piece off its goal stands upright (logit), from a crop of the frame
    around the piece (RGB, at the input's full resolution) and its soft mask: [N, 4,
    crop, crop] -> [N]. Trained by ``reflectvlm pretrain-upright`` on collected frames."""

    def __init__(self, channels: int) -> None:
        super().__init__(channels, masks=1)


def height_features(tops: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Per colour [B, len(COLORS)] tops (voxels) and presence (0/1) -> slot features
    [B, NUM_CLASSES, HEIGHT_FEATURES] (zero for the surfaces and absent colours)."""
    scaled = tops / TOP_FEATURE_SCALE
    features = torch.cat([present[..., None], scaled[..., None], fourier(scaled[..., None])], -1) * present[..., None]
    surfaces = features.new_zeros(features.shape[0], NUM_CLASSES - len(COLORS), HEIGHT_FEATURES)
    return torch.cat([features, surfaces], 1)


class ColorSlotVisionModel(PreTrainedModel):
    config_class = ColorSlotVisionConfig
    main_input_name = "pixel_values"
    base_model_prefix = "color_slots"
    _no_split_modules: list[str] = []

    def __init__(self, config: ColorSlotVisionConfig) -> None:
        super().__init__(config)
        c, d = config.conv_channels, config.hidden_size
        self.classifier = PixelClassifier(config.pixel_hidden)
        self.conv = nn.Sequential(  # on pixels and masks at a quarter of the mask side
            nn.Conv2d(3 + NUM_CLASSES, c, 3, padding=1), nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1), nn.GELU(),
        )
        g = config.occupancy_grid
        stats = MOMENTS + 6 * 2 * FOURIER_BANDS + g * g + config.shade_bins + 3  # class_statistics
        slot_in = c + stats * (2 if config.board_box is not None else 1)
        slot_in += config.pair_shade_bins * NUM_CLASSES * len(pair_offsets(config.pair_distances))
        if config.height_channels:
            self.height_reader = HeightReader(config.height_channels)
            slot_in += HEIGHT_FEATURES
        self.slot_mlp = nn.Sequential(nn.Linear(slot_in, d), nn.GELU(), nn.Linear(d, d))
        self.slot_embedding = nn.Parameter(torch.randn(NUM_CLASSES, d) * 0.02)
        self.global_proj = nn.Linear(c, d)
        self.global_embedding = nn.Parameter(torch.randn(config.global_tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, config.num_attention_heads, 2 * d, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.mixer = nn.TransformerEncoder(layer, config.num_hidden_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        if config.concept_hidden:
            self.concept_head = nn.Linear(d, len(CONCEPT_FACTS))  # fitted by `reflectvlm pretrain-concepts`
            self.pair_reader = PairReader(config.height_channels)  # trained by `reflectvlm pretrain-relations`
            self.concept_embed = nn.Sequential(nn.Linear(len(CONCEPTS) + 2 * FOURIER_BANDS, d), nn.GELU(),
                                               nn.Linear(d, d))
            self.concept_slots = nn.Parameter(torch.randn(NUM_CLASSES, d) * 0.02)
            self.concept_globals = nn.Parameter(torch.randn(config.global_tokens, d) * 0.02)
            self.concept_mixer = nn.TransformerEncoder(layer, config.num_hidden_layers, enable_nested_tensor=False)
            self.concept_norm = nn.LayerNorm(d)
        if config.upright_channels:
            self.upright_reader = UprightReader(config.upright_channels)
        if config.placed_top_channels:
            self.placed_top_reader = PlacedTopReader(config.placed_top_channels, config.placed_top_extra_stages)
        self._forced: torch.Tensor | None = None
        self._forced_readings: tuple[str, ...] = ()
        self._token_cache: OrderedDict[bytes, torch.Tensor] = OrderedDict()
        self._frozen = False
        self.post_init()

    @contextmanager
    def forcing(self, concepts: torch.Tensor, readings: Sequence[str] = ()):
        """Teacher forcing: inside, the tokens of the next forward passes are made from
        ``concepts`` [images, NUM_CLASSES, len(CONCEPTS)] (one row per image of the batch
        in order) instead of the concepts read off the pixels; the pixels are not read
        at all, so a forced step costs the language model's time only. A colour whose
        ``present`` is 0 is a row of zeros, as :meth:`read_concepts` gives it.
        ``readings`` (names in ORACLE_READINGS): only these come from ``concepts``, the
        rest are read off the pixels as usual (which reader's mistakes cost what)."""
        if not self.config.concept_hidden:
            raise ValueError("forcing concepts needs a board-concepts tower (concept_hidden > 0)")
        if concepts.dim() != 3 or tuple(concepts.shape[1:]) != (NUM_CLASSES, len(CONCEPTS)):
            raise ValueError(f"concepts must be [images, {NUM_CLASSES}, {len(CONCEPTS)}], got {tuple(concepts.shape)}")
        unknown = sorted(set(readings) - set(ORACLE_READINGS))
        if unknown:
            raise ValueError(f"readings must be among {', '.join(ORACLE_READINGS)}, got {', '.join(unknown)}")
        self._forced, self._forced_readings = concepts, tuple(readings)
        try:
            yield self
        finally:
            self._forced, self._forced_readings = None, ()

    def clear_token_cache(self) -> None:
        """Forget the cached tokens (after changing weights in place); a frozen tower's
        shared cache stays as it is for the other copies of its weights."""
        self._token_cache = OrderedDict()

    def freeze(self) -> None:
        """Train the model around this tower without changing it: its weights get no
        gradients, and every image's tokens are computed once (without gradients) and
        kept while among the last ``FROZEN_TOKEN_CACHE_ENTRIES`` seen, in training mode
        too. Reading the pixels is nearly all of a training step's time, and an epoch
        shows each frame about three times (goal, current, a reflection's future)."""
        self.requires_grad_(False)
        self._frozen = True
        key = self.weights_fingerprint()
        if key not in _FROZEN_CACHES:
            while len(_FROZEN_CACHES) >= FROZEN_CACHE_TOWERS:
                _FROZEN_CACHES.pop(next(iter(_FROZEN_CACHES)))
            _FROZEN_CACHES[key] = OrderedDict()
        self._token_cache = _FROZEN_CACHES[key]

    def weights_fingerprint(self) -> str:
        """A hash of every weight and buffer: two towers with one fingerprint read alike."""
        digest = hashlib.blake2b(digest_size=16)
        for name, tensor in sorted(self.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
        return digest.hexdigest()

    def train(self, mode: bool = True):
        if not self._frozen:  # a frozen tower's tokens stay what they were
            self.clear_token_cache()
        return super().train(mode)

    def _load_from_state_dict(self, *args, **kwargs):
        self.clear_token_cache()
        return super()._load_from_state_dict(*args, **kwargs)

    @property
    def patch_size(self) -> int:  # LLaVA reads it to split features by image size
        return self.config.patch_size

    def _init_weights(self, module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Conv2d)):
            nn.init.normal_(module.weight, std=0.02 if isinstance(module, nn.Linear) else 0.1)
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def _pooled(self, pixels: torch.Tensor) -> torch.Tensor:
        """The pixels at the masks' resolution (image_size / mask_pool), in float32."""
        pixels = pixels.float()
        return nn.functional.avg_pool2d(pixels, self.config.mask_pool) if self.config.mask_pool > 1 else pixels

    def board_masks(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The board's window of ``pixels`` [B, 3, H, W] (float32, at their full
        resolution) and its soft class masks: ([B, 3, h, w], [B, NUM_CLASSES, h, w])."""
        h, w = pixels.shape[-2:]
        x0, y0, x1, y1 = self.config.board_box
        window = pixels[:, :, round(y0 * h):round(y1 * h), round(x0 * w):round(x1 * w)]
        return window, self.classifier(window).softmax(1)

    def present_colors(self, board: torch.Tensor) -> torch.Tensor:
        """From :meth:`board_masks`' masks: [B, len(COLORS)] bool, the colours whose top
        the height reader reads (enough of them shows in the window)."""
        return board[:, : len(COLORS)].flatten(2).sum(2) >= self.config.height_min_area

    def piece_tops(self, window: torch.Tensor, board: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """From :meth:`board_masks`' window and masks: each colour's top in voxels and
        whether it is present in the window ([B, len(COLORS)] each; tops 0 where absent)."""
        present = self.present_colors(board)
        tops = window.new_zeros(present.shape)
        rows, colors = present.nonzero(as_tuple=True)
        if len(rows):
            tops[rows, colors] = self.read_with("heights", torch.cat([window[rows], board[rows, colors][:, None]], 1))
        return tops, present.to(window.dtype)

    def set_readings(self, consistent_relations: bool | None = None,
                     mirrored_readers: Sequence[str] | None = None) -> None:
        """Change how the readers' outputs are read (no weight changes; None: as it is):
        the pair reader's guesses made an order, the readers that read mirrored too."""
        if mirrored_readers is not None:
            self.config.mirrored_readers = checked_mirrored_readers(mirrored_readers, self.config)
        if consistent_relations is not None:
            self.config.consistent_relations = bool(consistent_relations)
        self.clear_token_cache()

    def read_with(self, reader: str, x: torch.Tensor) -> torch.Tensor:
        """The output of the window reader ``reader`` (in MIRRORABLE_READERS) on ``x``
        [N, C, h, w]; for one in the config's mirrored_readers, the mean of its outputs
        on ``x`` and on ``x`` mirrored left-right, read in one batch."""
        module = getattr(self, MIRRORABLE_MODULES[reader])
        if reader not in self.config.mirrored_readers:
            return module(x)
        both = module(torch.cat([x, x.flip(-1)]))
        return (both[: len(x)] + both[len(x):]) / 2

    def masks(self, pixels: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] in [0, 1] -> [B, NUM_CLASSES, H / pool, W / pool] soft class masks."""
        return self.classifier(self._pooled(pixels)).softmax(1)

    def slot_inputs(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-class pooled features [B, K, F] and the feature map [B, C, h, w]."""
        slots, features, _ = self._slot_inputs_and_tops(pixels)
        return slots, features

    def _slot_inputs_and_tops(self, pixels: torch.Tensor):
        """:meth:`slot_inputs` and what it read on the way for the height reader: (tops,
        present, window, window masks, the frame's masks at mask_pool) (None without a
        reader), so the concepts need not read them again."""
        # Masks and moments in float32 whatever the weights' dtype: in bfloat16 a centre
        # moves by whole pixels and the extent thresholds flip.
        full_pixels = pixels.float()
        pixels = self._pooled(pixels)
        masks = self.classifier(pixels).softmax(1)
        small = nn.functional.avg_pool2d(masks, 4)  # the feature map's grid
        dtype = self.slot_embedding.dtype
        features = _float32(self.conv, torch.cat([nn.functional.avg_pool2d(pixels, 4), small], 1))
        g = self.config.occupancy_grid
        stats = [class_statistics(masks, pixels, nn.functional.adaptive_avg_pool2d(small, g), self.config.shade_bins)]
        pool = nn.functional.adaptive_avg_pool2d(small, features.shape[-2:]).flatten(2)
        pool = pool / (pool.sum(2, keepdim=True) + 1e-3)
        stats.insert(0, pool @ features.flatten(2).transpose(1, 2))  # [B, K, C] mask-weighted features
        if self.config.board_box is not None:  # at the input's full resolution, whatever mask_pool is
            window, board = self.board_masks(full_pixels)
            stats.append(class_statistics(board, window, nn.functional.adaptive_avg_pool2d(board, g),
                                          self.config.shade_bins))
            if self.config.pair_distances:
                stats.append(pair_statistics(board, window, self.config.pair_distances, self.config.pair_shade_bins))
            if self.config.height_channels:
                # a fixed read-out here: the reader is trained on its own target (heights.py),
                # the language model's loss trains only how the slots use it
                with torch.no_grad():
                    tops = self.piece_tops(window, board)
                    stats.append(height_features(*tops))
        pooled, full, *board_stats = stats
        # the full frame's layout as before board_box and shade_bins existed, so older checkpoints load unchanged
        slots = torch.cat([full[..., :-3], pooled, full[..., -3:], *board_stats], -1).to(dtype)
        return slots, features.to(dtype), (*tops, window, board, masks) if self.config.height_channels else None

    def forward(self, pixel_values: torch.Tensor, output_hidden_states: bool | None = None,
                return_dict: bool | None = True, **kwargs) -> BaseModelOutputWithPooling:
        if self._forced is not None:
            if len(self._forced) != len(pixel_values):
                raise ValueError(f"forced concepts for {len(self._forced)} images, the batch has {len(pixel_values)}")
            forced = self._forced.to(pixel_values.device, torch.float32)
            if self._forced_readings:
                tokens = self.concept_tokens(self.read_concepts(pixel_values, forced, self._forced_readings))
            else:
                tokens = self.concept_tokens(forced * (forced[..., CONCEPTS.index("present"), None] > 0.5))
        elif (self.training or torch.is_grad_enabled()) and not self._frozen:
            tokens = self._tokens(pixel_values)
        else:
            tokens = self._cached_tokens(pixel_values)
        return BaseModelOutputWithPooling(last_hidden_state=tokens, pooler_output=tokens.mean(1),
                                          hidden_states=(tokens,))

    def _cached_tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """Tokens per image, each image computed once while it stays among the last
        ``TOKEN_CACHE_ENTRIES`` seen: scoring a step sends the episode's goal frame
        again, and reflection the frame the proposal just saw."""
        weights = self.slot_embedding  # a model moved to another device or dtype computes afresh
        where = f"{weights.device}/{weights.dtype}".encode()
        keys = [where + hashlib.blake2b(image.detach().float().cpu().contiguous().numpy().tobytes(),
                                        digest_size=16).digest() for image in pixel_values]
        missing = [i for i, key in enumerate(keys) if key not in self._token_cache]
        fresh = {}
        if missing:
            with torch.no_grad():  # in chunks: a few images at a time keep the feature maps in cache
                computed = torch.cat([self._tokens(pixel_values[missing[i:i + TOKEN_CHUNK]])
                                      for i in range(0, len(missing), TOKEN_CHUNK)])
            fresh = {keys[i]: tokens for i, tokens in zip(missing, computed, strict=True)}
        rows = []
        for key in keys:
            tokens = fresh.get(key)
            if tokens is None:
                tokens = self._token_cache[key]
                self._token_cache.move_to_end(key)
            rows.append(tokens)
        for key, tokens in fresh.items():
            self._token_cache[key] = tokens
        while len(self._token_cache) > (FROZEN_TOKEN_CACHE_ENTRIES if self._frozen else TOKEN_CACHE_ENTRIES):
            self._token_cache.popitem(last=False)
        return torch.stack(rows)

    def _tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        if self.config.concept_hidden:
            return self.concept_tokens(self.read_concepts(pixel_values))
        return self._slot_tokens(pixel_values)

    def _slot_tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self._tokens_of(*self.slot_inputs(pixel_values.to(self.slot_embedding.dtype)))

    def _tokens_of(self, slots: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The slot tokens from :meth:`slot_inputs`' features and feature map."""
        slot_tokens = self.slot_mlp(slots) + self.slot_embedding
        g = int(math.isqrt(self.config.global_tokens))
        pooled = nn.functional.adaptive_avg_pool2d(features, (g, self.config.global_tokens // g))
        global_tokens = self.global_proj(pooled.flatten(2).transpose(1, 2)) + self.global_embedding
        return self.norm(self.mixer(torch.cat([slot_tokens, global_tokens], 1)))

    def read_concepts(self, pixel_values: torch.Tensor, truth: torch.Tensor | None = None,
                      readings: Sequence[str] = ()) -> torch.Tensor:
        """What the frames show, per class: [B, NUM_CLASSES, len(CONCEPTS)] in [0, 1]
        (the surfaces' rows zero): presence and the facts from the slot tokens by the
        concept head, the tops from the height reader (read once, for the slots and
        here), the relations from the pair reader on a frame that shows the goal
        (:meth:`read_relations`). A colour read as absent is a row of zeros: the language model then sees
        exactly what teacher forcing showed it for the colours not in a puzzle. The
        perception under the bottleneck is fixed here (trained by pretrain-vision,
        pretrain-heights, pretrain-concepts and pretrain-relations): no gradients flow
        into it. ``readings`` (ORACLE_READINGS) are taken from ``truth`` (true concepts
        of the same shape as the result) instead of being read; what is derived from
        them (which colours are read, which frames show the goal) follows."""
        with torch.no_grad():
            pixels = pixel_values.to(self.slot_embedding.dtype)
            slots, features, (tops, in_window, window, board, masks) = self._slot_inputs_and_tops(pixels)
            facts = torch.sigmoid(self.concept_head(self._tokens_of(slots, features)[:, : len(COLORS)]).float())
            truth = None if truth is None else truth[:, : len(COLORS)].to(facts)
            for name in readings:
                if name in CONCEPT_FACTS:
                    facts[..., CONCEPT_FACTS.index(name)] = truth[..., CONCEPT_FACTS.index(name)]
            present = facts[..., CONCEPTS.index("present")] > self.config.presence_threshold
            if self.config.upright_channels and "upright" not in readings:
                upright = CONCEPT_FACTS.index("upright")
                off_goal = present & (facts[..., CONCEPT_FACTS.index("at_goal")] <= 0.5)
                rows, colors = off_goal.nonzero(as_tuple=True)
                if len(rows):
                    crops = self.piece_crops(pixels.float(), masks, rows, colors)
                    facts[rows, colors, upright] = torch.sigmoid(self.read_with("upright", crops))
            if "relations" in readings:
                relations = truth[..., CONCEPTS.index(RELATIONS[0]):]
            else:
                relations = self.read_relations(window, board, present, present & (in_window > 0.5), facts)
            # as perception.true_concepts has them: a top only for a piece read in its
            # place, "top_read" for one in the board (in place or stuck); a held piece or
            # one on the table that shows in the window has neither
            at_goal = facts[..., CONCEPT_FACTS.index("at_goal")] > 0.5
            in_board = (at_goal | (facts[..., CONCEPT_FACTS.index("misplaced")] > 0.5)).float() * in_window
            if self.config.placed_top_channels:
                tops = self.placed_tops(window, board, (in_window > 0.5) & at_goal)
            top = tops.clamp(min=0) / CONCEPT_TOP_RANGE * in_window * at_goal
            if "top" in readings:
                top, in_board = truth[..., CONCEPTS.index("top")], truth[..., CONCEPTS.index("top_read")]
            concepts = torch.cat([facts, top[..., None], in_board[..., None], relations], -1)
            concepts = concepts * present[..., None]
            surfaces = concepts.new_zeros(concepts.shape[0], NUM_CLASSES - len(COLORS), len(CONCEPTS))
            return torch.cat([concepts, surfaces], 1)

    def piece_crops(self, pixels: torch.Tensor, masks: torch.Tensor, rows: torch.Tensor, colors: torch.Tensor
                    ) -> torch.Tensor:
        """For each (frame ``rows[i]``, colour ``colors[i]``): the square of side
        ``upright_crop`` of ``pixels`` [B, 3, H, W] (float32, full resolution) centred on
        the colour's pixels (where its mask in ``masks`` [B, NUM_CLASSES, h, w], the
        frame's masks at mask_pool, is over a half; zeros beyond the frame), with that
        colour's mask read again at full resolution: [N, 4, crop, crop]."""
        side, (h, w) = self.config.upright_crop, pixels.shape[-2:]
        if not len(rows):
            return pixels.new_zeros(0, 4, side, side)
        scale = h / masks.shape[-2]
        weights = masks[rows, colors]
        weights = weights * (weights > 0.5) + 1e-6  # a colour with no confident pixel: the frame's centre
        ys = torch.arange(weights.shape[-2], dtype=weights.dtype)[:, None]
        xs = torch.arange(weights.shape[-1], dtype=weights.dtype)[None, :]
        total = weights.sum((1, 2))
        cy = ((weights * ys).sum((1, 2)) / total + 0.5) * scale
        cx = ((weights * xs).sum((1, 2)) / total + 0.5) * scale
        padded = nn.functional.pad(pixels, (side, side, side, side))
        top = (cy - side / 2).round().long().clamp(-side, h) + side
        left = (cx - side / 2).round().long().clamp(-side, w) + side
        crops = torch.stack([padded[r, :, t:t + side, x:x + side]
                             for r, t, x in zip(rows.tolist(), top.tolist(), left.tolist(), strict=True)])
        mask = self.classifier(crops).softmax(1)[torch.arange(len(colors)), colors]
        return torch.cat([crops, mask[:, None]], 1)

    def add_upright_reader(self, channels: int, crop: int) -> None:
        """Give a board-concepts tower an upright reader (started afresh) and record it
        in the config, so the checkpoint saved next builds and loads it."""
        if not self.config.concept_hidden:
            raise ValueError("an upright reader needs a board-concepts tower (concept_hidden > 0)")
        self.config.upright_channels, self.config.upright_crop = int(channels), int(crop)
        self.upright_reader = UprightReader(channels).to(self.slot_embedding.device)
        self.clear_token_cache()

    def add_placed_top_reader(self, channels: int, extra_stages: int = 0) -> None:
        """Give a board-concepts tower a placed-top reader and record it in the config.
        It starts as a copy of the height reader when it has its width and no extra
        stages (it then reads the goal tops of the pieces in place from the first step),
        afresh otherwise."""
        if not self.config.concept_hidden:
            raise ValueError("a placed-top reader needs a board-concepts tower (concept_hidden > 0)")
        if channels < 1 or extra_stages < 0:
            raise ValueError(f"the placed-top reader's width must be >= 1 and its extra stages >= 0, "
                             f"got {channels} and {extra_stages}")
        self.config.placed_top_channels, self.config.placed_top_extra_stages = int(channels), int(extra_stages)
        self.placed_top_reader = PlacedTopReader(channels, extra_stages).to(self.slot_embedding.device)
        if channels == self.config.height_channels and not extra_stages:
            self.placed_top_reader.copy_height_reader(self.height_reader)
        else:
            self.placed_top_reader.restart()
        self.clear_token_cache()

    def placed_tops(self, window: torch.Tensor, board: torch.Tensor, readable: torch.Tensor) -> torch.Tensor:
        """From :meth:`board_masks`' window and masks: the placed-top reader's tops in
        voxels [B, len(COLORS)] for the ``readable`` colours ([B, len(COLORS)] bool: in
        the window and read in their place), zero elsewhere."""
        tops = window.new_zeros(readable.shape, dtype=torch.float32)
        rows, colors = readable.nonzero(as_tuple=True)
        if len(rows):
            tops[rows, colors] = self.placed_top_reader(torch.cat([window[rows], board[rows, colors][:, None]], 1))
        return tops

    def read_relations(self, window: torch.Tensor, board: torch.Tensor, present: torch.Tensor,
                       readable: torch.Tensor, facts: torch.Tensor) -> torch.Tensor:
        """From :meth:`board_masks`' window and masks: [B, len(COLORS), len(COLORS)],
        entry (b, a) the chance that colour a must go in before colour b, read on the
        frames that show a goal (every ``present`` colour read in its place, none held,
        at least two ``readable`` in the window; each [B, len(COLORS)] bool) for every
        ordered pair of readable colours; zero elsewhere."""
        relations = window.new_zeros(len(window), len(COLORS), len(COLORS), dtype=torch.float32)
        placed = (facts[..., CONCEPT_FACTS.index("at_goal")] > 0.5) & (facts[..., CONCEPT_FACTS.index("held")] < 0.5)
        goal_like = (readable.sum(1) >= 2) & (placed | ~present).all(1)
        if not goal_like.any():
            return relations
        cases = [(f, a, b) for f in goal_like.nonzero()[:, 0].tolist()
                 for a in readable[f].nonzero()[:, 0].tolist()
                 for b in readable[f].nonzero()[:, 0].tolist() if a != b]
        f, a, b = (torch.tensor(x) for x in zip(*cases, strict=True))
        logits = self.read_with("relations", torch.cat([window[f], board[f, a][:, None], board[f, b][:, None]], 1))
        relations[f, b, a] = torch.sigmoid(logits)
        return consistent_relations(relations) if self.config.consistent_relations else relations

    def concept_tokens(self, concepts: torch.Tensor) -> torch.Tensor:
        """[B, NUM_CLASSES, len(CONCEPTS)] -> the tokens [B, num_tokens, hidden]."""
        concepts = concepts.to(self.concept_slots.dtype)
        top = concepts[..., CONCEPTS.index("top"), None] * (CONCEPT_TOP_RANGE / TOP_FEATURE_SCALE)
        slots = self.concept_embed(torch.cat([concepts, fourier(top)], -1)) + self.concept_slots
        glob = self.concept_globals.expand(len(concepts), -1, -1)
        return self.concept_norm(self.concept_mixer(torch.cat([slots, glob], 1)))


AutoConfig.register(MODEL_TYPE, ColorSlotVisionConfig)
AutoModel.register(ColorSlotVisionConfig, ColorSlotVisionModel)


def consistent_relations(relations: torch.Tensor) -> torch.Tensor:
    """The pair reader's chances [B, K, K] (entry (b, a): colour a goes in before b)
    made an order: of a pair and its reverse at most one precedes (the likelier), then
    what precedes what precedes precedes too (transitive closure, a chain as strong as
    its weakest link), then the first rule again for the cycles the closure closed. Only
    decisions change: a dropped chance is pulled under 0.5, an added one is its chain's."""
    before = relations.transpose(1, 2).float()  # (a, b): a before b

    def antisymmetric(p: torch.Tensor) -> torch.Tensor:
        reverse = p.transpose(1, 2)
        upper = torch.ones(p.shape[1:], dtype=torch.bool, device=p.device).triu(1)
        loses = (p < reverse) | ((p == reverse) & upper)  # a tie keeps the lower-triangle one
        return torch.where((p > 0.5) & (reverse > 0.5) & loses, torch.minimum(p, 1 - reverse), p)

    before = antisymmetric(before)
    strength = torch.where(before > 0.5, before, torch.zeros_like(before))
    for k in range(before.shape[1]):  # Floyd-Warshall over max-min chains
        strength = torch.maximum(strength, torch.minimum(strength[:, :, k, None], strength[:, None, k, :]))
    eye = torch.eye(before.shape[1], dtype=torch.bool, device=before.device)
    closed = torch.where((strength > 0.5) & ~eye, torch.maximum(before, strength), before)
    return antisymmetric(closed).transpose(1, 2).to(relations.dtype)


def palette_pixels(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` pixels of every class as the scene's lights render them: the surface
    colour times a shading factor (ambient 0.3 plus the diffuse share a face gets),
    a little specular white and noise. Returns ([n * K, 3], [n * K] class ids)."""
    base = torch.tensor(CLASS_RGB).repeat_interleave(n, 0)
    labels = torch.arange(NUM_CLASSES).repeat_interleave(n)
    shade = 0.3 + 0.75 * torch.rand(base.shape[0], 1, generator=generator)
    specular = 0.05 * torch.rand(base.shape[0], 1, generator=generator)
    noise = 0.01 * torch.randn(base.shape, generator=generator)
    return (base * shade + specular + noise).clamp(0, 1), labels


def pretrain_pixel_classifier(model: ColorSlotVisionModel, steps: int = 300, seed: int = 0) -> float:
    """Start the per-pixel classifier from the palette under the scene's lights
    (seconds on a CPU); training then refines it on real frames through the loss.
    Returns the accuracy on fresh palette pixels."""
    generator = torch.Generator().manual_seed(seed)
    classifier = model.classifier
    optimizer = torch.optim.Adam(classifier.parameters(), lr=1e-2)
    for _ in range(steps):
        pixels, labels = palette_pixels(64, generator)
        logits = classifier(pixels.T.reshape(1, 3, -1, 1))[0, :, :, 0].T
        loss = nn.functional.cross_entropy(logits, labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    optimizer.zero_grad(set_to_none=True)  # or the first training step adds these gradients to its own
    with torch.no_grad():
        pixels, labels = palette_pixels(256, generator)
        logits = classifier(pixels.T.reshape(1, 3, -1, 1))[0, :, :, 0].T
        return float((logits.argmax(1) == labels).float().mean())
