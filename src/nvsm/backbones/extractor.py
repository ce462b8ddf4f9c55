"""The common wrapper of every backbone: :class:`FeatureExtractor`, images in [0, 1] -> unit-norm
features at stride 8 (the contract in :mod:`nvsm.backbones`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from nvsm.backbones.decoders import _upsample_to
from nvsm.checks import check_shape
from nvsm.configs.model import PRETRAINED_STRIDES, check_strides  # noqa: F401  (re-exported)

STRIDE = 8


class FeatureExtractor(nn.Module):
    """Images in [0, 1] -> L2-normalised dense features at stride 8.

    ``forward(images)``: ``(B, 3, H, W)`` float RGB in [0, 1], ``H % 8 == W % 8 == 0`` ->
    ``(B, dim, H/8, W/8)`` with unit L2 norm over channels. Computation: normalise the input with
    the ``input_mean``/``input_std`` buffers (shape ``(1, 3, 1, 1)``), run ``body`` (trunk +
    decoder, giving ``(B, body_channels, H/8, W/8)``), then ``head`` (one 1x1 conv with bias to
    ``dim``), then L2-normalise. The same path runs in train and eval mode.

    Attributes:
        stride: 8 (image pixels per feature cell).
        dim: output channels.
        name: registry name of the backbone.
        pretrained: whether ImageNet weights were loaded into the trunk.
        body_channels: channels of the decoder output (input of ``head``).
        input_mean, input_std: the input normalisation buffers, ``(1, 3, 1, 1)``.
    """

    stride: int = STRIDE

    def __init__(
        self,
        body: nn.Module,
        body_channels: int,
        dim: int,
        name: str,
        pretrained: bool,
        mean: Sequence[float],
        std: Sequence[float],
    ) -> None:
        super().__init__()
        self.body = body
        self.body_channels = int(body_channels)
        self.head = nn.Conv2d(self.body_channels, int(dim), kernel_size=1, bias=True)
        self.dim = int(dim)
        self.name = str(name)
        self.pretrained = bool(pretrained)
        self.register_buffer("input_mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("input_std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def _check_images(self, images: torch.Tensor) -> tuple[int, int]:
        dims = check_shape(images, ("B", 3, "H", "W"), "images")
        if not images.is_floating_point():
            raise ValueError(f"images: expected a float tensor with values in [0, 1], got dtype {images.dtype}")
        h, w = dims["H"], dims["W"]
        if h % self.stride or w % self.stride or h == 0 or w == 0:
            raise ValueError(
                f"images: height and width must be positive multiples of {self.stride}, "
                f"got {h}x{w} (pad or crop the images, e.g. to "
                f"{max(self.stride, h // self.stride * self.stride)}x"
                f"{max(self.stride, w // self.stride * self.stride)})"
            )
        return h, w

    def normalize_input(self, images: torch.Tensor) -> torch.Tensor:
        """``(images - input_mean) / input_std`` for images in [0, 1]."""
        return (images - self.input_mean) / self.input_std

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        """Decoder features before the head: ``(B, body_channels, H/8, W/8)``, not normalised."""
        h, w = self._check_images(images)
        feats = self.body(self.normalize_input(images))
        expected = (h // self.stride, w // self.stride)
        if tuple(feats.shape[-2:]) != expected:  # internal consistency, not a user error
            raise RuntimeError(
                f"backbone {self.name!r} produced a {tuple(feats.shape[-2:])} map for a {h}x{w} "
                f"input, expected {expected}"
            )
        return feats

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, dim, H/8, W/8)``, unit L2 norm over channels."""
        return F.normalize(self.head(self.forward_features(images)), p=2.0, dim=1)

    def pretrained_features(self, images: torch.Tensor, strides: Sequence[int] = PRETRAINED_STRIDES) -> torch.Tensor:
        """The trunk's own (ImageNet) features on the stride-8 grid, without the decoder and head:
        ``(B, 3, H, W)`` in [0, 1] -> ``(B, C, H/8, W/8)``, unit L2 norm over channels. The trunk's
        maps at ``strides`` (a non-empty subset of 8, 16, 32) are each normalised (so they weigh
        equally), bilinearly upsampled to stride 8 and concatenated. ``C`` is the sum of their
        channels: effnet-lite0 has 40 / 112 / 320 at strides 8 / 16 / 32, resnet50 512 / 1024 / 2048.

        These are NVSM's starting features (paper section 3.2: "an ImageNet pre-trained CNN"):
        the decoder and head of a fresh model are randomly initialised, the trunk is not. Strides
        (8, 16) match car poses well; on the rendered aeroplanes and boats the deeper (16, 32) match
        better (docs/method.md, deviation 14).

        Raises:
            NotImplementedError: the backbone's body has no ``trunk_maps``.
            ValueError: ``strides`` is empty or names a stride other than 8, 16, 32.
        """
        self._check_images(images)
        strides = check_strides(strides)
        if not hasattr(self.body, "trunk_maps"):
            raise NotImplementedError(f"backbone {self.name!r} does not expose its trunk's maps")
        maps = dict(zip((8, 16, 32), self.body.trunk_maps(self.normalize_input(images))))
        ref = maps[8]
        parts = [
            F.normalize(maps[x] if x == 8 else _upsample_to(maps[x], ref, align_corners=False), dim=1) for x in strides
        ]
        return F.normalize(torch.cat(parts, 1), dim=1)

    def freeze_early(self, stages: int) -> int:
        """Freeze the trunk's stem and its first ``stages`` stages (generic low-level filters):
        their parameters stop receiving gradients and their BatchNorms stay in eval mode (ImageNet
        statistics). Cuts the CPU training step by about a fifth for 2 effnet-lite0 stages.
        ``stages < 0`` (or at least the trunk's number of stages: 7 for effnet-lite0, 4 for
        resnet50) freezes the whole trunk, so that only the decoder and the head train and the
        ImageNet features that the decoder reads stay as they are.
        Returns the number of frozen parameters."""
        if stages < 0:
            stages = 1 << 30
        mods = self.body.early_modules(stages) if hasattr(self.body, "early_modules") else []
        self._frozen = list(mods)
        n = 0
        for m in self._frozen:
            for p in m.parameters():
                p.requires_grad_(False)
                n += p.numel()
        if self.training:
            for m in self._frozen:
                m.eval()
        return n

    def trunk_parameters(self) -> list[nn.Parameter]:
        """The parameters of the ImageNet trunk (everything but ``body.decoder`` and ``head``)."""
        dec = getattr(self.body, "decoder", None)
        skip = {id(p) for p in self.head.parameters()}
        if dec is not None:
            skip |= {id(p) for p in dec.parameters()}
        return [p for p in self.parameters() if id(p) not in skip]

    def train(self, mode: bool = True) -> FeatureExtractor:
        super().train(mode)
        for m in getattr(self, "_frozen", []):
            m.eval()
        return self

    def extra_repr(self) -> str:
        return f"name={self.name!r}, dim={self.dim}, stride={self.stride}, pretrained={self.pretrained}"
