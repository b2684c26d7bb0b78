"""The convolutional torso for Atari frames (thesis sec. 3.8.2, Figure 3; ``--policy-torso cnn``).

The thesis: "two convolutional layers with 16 channels and stride 2, followed by one
fully-connected layer with 20 units, yielding 33,500 parameters"; the figure with the filter
sizes did not survive. On the 84×84 frames of the Mnih preprocessing no filter sizes reach that
count (two stride-2 layers leave at least 13×13×16 features, and any choice has ≥ 93,532
parameters), so this torso first averages 2×2 pixel blocks (no parameters) and then applies:

    uint8 [B, 4, 84, 84] / 255 → avg-pool 2×2 → [B, 4, 42, 42]
    → conv 4×4, stride 2, 16 channels, ReLU → [B, 16, 20, 20]
    → conv 4×4, stride 2, 16 channels, ReLU → [B, 16, 9, 9]
    → fully connected 1296 → 20, ReLU

With the policy's 8 logits (3 + 3 + 2) that is 1,040 + 4,112 + 25,940 + 168 = 31,260
parameters (the thesis: about 33,500); the value function's scalar head makes it 31,113.

Memory and speed: the 2×2 average is four strided adds (bit for bit ``avg_pool2d``, about 3×
faster on a sampler's 8 frames). Without autograd a batch runs in chunks of :data:`CHUNK` rows;
with autograd a batch of more than :data:`GRAD_CHUNK` rows runs in checkpointed chunks
(``torch.utils.checkpoint``): the graph keeps each chunk's rows (for
:class:`~optexp.data.FrameStacks`, only their indices) and recomputes the chunk's activations
in the backward pass, so the gradient of Table 3's 100K-step batch needs tens of MB beyond the
frames instead of one float32 copy of all its frames (11 GB) and their activations.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from optexp.data import FrameStacks, Obs, as_tensor
from optexp.errors import ConfigError
from optexp.models.torsos import register_torso

FC_UNITS = 20  # sec. 3.8.2
CHANNELS = 16
KERNEL = 4
STRIDE = 2
POOL = 2
# Rows per chunk without autograd, and per checkpointed chunk with it. 256 rows keep every
# temporary (the float32 frames: 29 MB) under glibc's 32 MB mmap threshold, so freed blocks are
# reused instead of mapped afresh: with 2048 rows a forward pass spent a third of its time in
# page faults (8192 rows: 2.6M minor faults, no-grad 1.6x and gradient 1.6-2x slower).
CHUNK = 256
GRAD_CHUNK = 256


def _out(n: int, k: int, s: int) -> int:
    return (n - k) // s + 1


def avg_pool_2x2(x: Tensor) -> Tensor:
    """``[..., H, W] -> [..., H // 2, W // 2]``, the mean of each 2×2 block: the same four
    additions in the same order as ``torch.nn.functional.avg_pool2d(x, 2)`` (so the same bits),
    as strided adds (faster on small batches)."""
    h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
    x = x[..., :h, :w]
    return (
        ((x[..., 0::2, 0::2] + x[..., 0::2, 1::2]) + x[..., 1::2, 0::2]) + x[..., 1::2, 1::2]
    ) / 4


class ConvTorso(nn.Module):
    """``[B, C, H, W]`` frames (uint8 0-255 or float) -> ``[B, F]`` features (see the module
    docstring). Without autograd the batch is processed in chunks of :data:`CHUNK` rows, so a
    100K-frame batch never becomes one float32 tensor; frames stored once
    (:class:`~optexp.data.FrameStacks`) are gathered a chunk at a time."""

    def __init__(self, *, obs_shape: tuple[int, ...], fc: Sequence[int]) -> None:
        super().__init__()
        if len(obs_shape) != 3:
            raise ConfigError(
                f"the cnn torso reads [channels, height, width] frames, got observations of "
                f"shape {obs_shape}: use --policy-torso mlp"
            )
        c, h, w = obs_shape
        h, w = h // POOL, w // POOL
        for _ in range(2):
            h, w = _out(h, KERNEL, STRIDE), _out(w, KERNEL, STRIDE)
        if h < 1 or w < 1:
            raise ConfigError(f"frames of shape {obs_shape} are too small for the cnn torso")
        if POOL != 2:
            raise ConfigError(f"the cnn torso pools 2×2 blocks, not {POOL}")
        self.conv1 = nn.Conv2d(c, CHANNELS, KERNEL, STRIDE)
        self.conv2 = nn.Conv2d(CHANNELS, CHANNELS, KERNEL, STRIDE)
        sizes = [CHANNELS * h * w, *fc]
        self.fcs = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.width = sizes[-1]
        layers: list[Any] = [self.conv1, self.conv2, *self.fcs]
        for m in layers:
            nn.init.orthogonal_(m.weight, gain=2.0**0.5)
            nn.init.zeros_(m.bias)

    def _forward(self, x: Tensor) -> Tensor:
        # uint8 / 255 into a fresh float copy (in place: the same bits as x.float() / 255)
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
        x = torch.relu(self.conv2(torch.relu(self.conv1(avg_pool_2x2(x)))))
        x = x.flatten(1)
        for fc in self.fcs:
            x = torch.relu(fc(x))
        return x

    def _forward_stacks(self, frames: Tensor, index: Tensor) -> Tensor:
        return self._forward(FrameStacks(frames=frames, index=index).tensor())

    def forward(self, x: Obs) -> Tensor:
        """``x``: a tensor or :class:`~optexp.data.FrameStacks` (gathered chunk by chunk)."""
        n = x.shape[0]
        grad = torch.is_grad_enabled()
        if n <= (GRAD_CHUNK if grad else CHUNK):
            return self._forward(as_tensor(x))
        step = GRAD_CHUNK if grad else CHUNK
        out: list[Tensor] = []
        for i in range(0, n, step):
            if isinstance(x, FrameStacks):
                idx = x.index[i : i + step]
                if grad:  # the graph keeps the indices only
                    y = checkpoint(self._forward_stacks, x.frames, idx, use_reentrant=False)
                else:
                    y = self._forward_stacks(x.frames, idx)
            else:
                c = x[i : i + step]
                y = checkpoint(self._forward, c, use_reentrant=False) if grad else self._forward(c)
            out.append(y)
        return torch.cat(out)


@register_torso("cnn")
def cnn_torso(obs_shape: tuple[int, ...], hidden: Sequence[int]) -> tuple[list[nn.Module], int]:
    """The Atari CNN; ``hidden`` are the fully-connected widths (empty: the thesis's 20)."""
    torso = ConvTorso(obs_shape=obs_shape, fc=tuple(hidden) or (FC_UNITS,))
    return [torso], torso.width
