"""Layers shared by the models: channels-last convolution helpers and the convolutional GRU cell.

Maps inside the models are channels last: a (B, H, W, C) tensor permuted to NCHW is a
channels-last NCHW tensor, so 3x3 convolutions run on it without a copy and 1x1 layers are
``nn.Linear`` on the last axis (much faster on CPU).
"""

from __future__ import annotations

import torch
from torch import nn


def channels_last(module: nn.Module) -> nn.Module:
    """Store 4-D weights channels-last (1.5-3x faster small convolutions on CPU)."""
    return module.to(memory_format=torch.channels_last)


def conv_nhwc(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a 2-D convolution to a channels-last map (B, H, W, C) -> (B, H', W', C') without a copy."""
    return conv(x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)


class ConvGRUCell(nn.Module):
    """3x3 convolutional GRU: h' = (1 - z) h + z tanh(W [x, r h])."""

    def __init__(self, in_channels: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 2 * hidden, 3, padding=1)
        self.candidate = nn.Conv2d(in_channels + hidden, hidden, 3, padding=1)
        channels_last(self)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x (B, Cin, H, W), h (B, hidden, H, W) -> h' (B, hidden, H, W)."""
        xh = torch.cat([x, h], 1).contiguous(memory_format=torch.channels_last)
        z, r = torch.sigmoid(self.gates(xh)).chunk(2, dim=1)
        xrh = torch.cat([x, r * h], 1).contiguous(memory_format=torch.channels_last)
        return (1 - z) * h + z * torch.tanh(self.candidate(xrh))

