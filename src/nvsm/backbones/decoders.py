"""Decoders that fuse a trunk's stride 8/16/32 maps into one stride-8 map: :class:`LiteDecoder`
(``effnet-lite0``) and NeMo's ``ResNetExt`` (:class:`NeMoResNetDecoder`, ``resnet50``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _upsample_to(x: torch.Tensor, ref: torch.Tensor, align_corners: bool) -> torch.Tensor:
    """Bilinear resize of ``x`` to ``ref``'s spatial size.

    For sizes that are exact doubles this equals NeMo's ``Upsample(scale_factor=2)``; for odd
    sizes (inputs that are multiples of 8 but not of 32) it replaces NeMo's zero padding.
    """
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=align_corners)


def _conv_bn_relu(cin: int, cout: int, bias: bool) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel_size=3, padding=1, bias=bias),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class LiteDecoder(nn.Module):
    """Light U-Net-style decoder fusing stride 8/16/32 maps into one stride-8 map.

    ``forward(c8, c16, c32)`` with ``c8: (B, in8, H/8, W/8)``, ``c16: (B, in16, H/16, W/16)``,
    ``c32: (B, in32, H/32, W/32)`` (ceil sizes) returns ``(B, width, H/8, W/8)``::

        t32 = CBR(c32)                              # 3x3 conv + BN + ReLU, in32 -> width
        t16 = CBR(cat[c16, up(t32)])                # in16 + width -> width, stride 16
        t8  = CBR(cat[c8,  up(t16)])                # in8  + width -> width, stride 8

    ``up`` is bilinear resizing to the skip's size (``align_corners=False``); convs have no bias
    (BN follows).
    """

    def __init__(self, in_channels: Sequence[int], width: int = 128) -> None:
        super().__init__()
        in8, in16, in32 = (int(c) for c in in_channels)
        self.width = int(width)
        self.reduce32 = _conv_bn_relu(in32, self.width, bias=False)
        self.fuse16 = _conv_bn_relu(in16 + self.width, self.width, bias=False)
        self.fuse8 = _conv_bn_relu(in8 + self.width, self.width, bias=False)

    def forward(self, c8: torch.Tensor, c16: torch.Tensor, c32: torch.Tensor) -> torch.Tensor:
        t = self.reduce32(c32)
        t = self.fuse16(torch.cat([c16, _upsample_to(t, c16, align_corners=False)], dim=1))
        return self.fuse8(torch.cat([c8, _upsample_to(t, c8, align_corners=False)], dim=1))


class _DoubleConv(nn.Module):
    """NeMo's ``DoubleConv``: [3x3 conv (pad 1, bias) + BN + ReLU] x 2, ``cin -> mid -> cout``."""

    def __init__(self, cin: int, cout: int, mid: int | None = None) -> None:
        super().__init__()
        mid = cout if mid is None else mid
        self.double_conv = nn.Sequential(_conv_bn_relu(cin, mid, True), _conv_bn_relu(mid, cout, True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.double_conv(x)


class _Up(nn.Module):
    """NeMo's ``Up``: bilinear x2 (``align_corners=True``), ``cat([skip, up(x)])``, DoubleConv."""

    def __init__(self, cin: int, cout: int, mid: int) -> None:
        super().__init__()
        self.conv = _DoubleConv(cin, cout, mid)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([skip, _upsample_to(x, skip, align_corners=True)], dim=1))


class NeMoResNetDecoder(nn.Module):
    """NeMo's ``ResNetExt`` decoder: ResNet-50 layer2/3/4 -> 256 channels at stride 8.

    ``forward(x1, x2, x3)`` with ``x1: (B, 512, H/8, W/8)`` (layer2), ``x2: (B, 1024, H/16, W/16)``
    (layer3), ``x3: (B, 2048, H/32, W/32)`` (layer4) returns ``(B, 256, H/8, W/8)``::

        u0  = DoubleConv(2048 -> 1024)(x3)
        u1  = Up(2048, mid 1024, out 512)(u0, x2)
        out = Up(1024, mid 512, out 256)(u1, x1)
    """

    out_channels = 256

    def __init__(self) -> None:
        super().__init__()
        self.inc = _DoubleConv(2048, 1024)
        self.up1 = _Up(2048, 512, mid=1024)
        self.up2 = _Up(1024, 256, mid=512)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, x3: torch.Tensor) -> torch.Tensor:
        return self.up2(self.up1(self.inc(x3), x2), x1)
