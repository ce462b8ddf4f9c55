"""ResNet-50, the paper's backbone: torchvision's network with ``IMAGENET1K_V1`` weights (downloaded at
run time into torch's hub cache, ``$TORCH_HOME/hub/checkpoints``, waiting at most
:data:`nvsm.io.DOWNLOAD_TIMEOUT` seconds for the server) and NeMo's decoder
(:class:`~nvsm.backbones.decoders.NeMoResNetDecoder`).
"""

from __future__ import annotations

import torch
from torch import nn

from nvsm.backbones.decoders import NeMoResNetDecoder


class _ResNet50Body(nn.Module):
    """torchvision ResNet-50 up to layer4 + :class:`NeMoResNetDecoder` (NeMo's ``ResNetExt``).

    Input: normalised ``(B, 3, H, W)``; output ``(B, 256, H/8, W/8)``.
    """

    def __init__(self, pretrained: bool) -> None:
        """The network, with torchvision's ImageNet weights when ``pretrained``.

        Raises:
            RuntimeError: ``pretrained`` and the weights are neither cached nor downloadable (no
                internet, a server that stalls :data:`nvsm.io.DOWNLOAD_TIMEOUT` seconds, a
                corrupt file); one line naming the URL, the cache path and the offline backbone.
        """
        super().__init__()
        from torchvision.models import ResNet50_Weights, resnet50

        from nvsm.io import download_timeout, is_timeout

        net = resnet50(weights=None)
        if pretrained:
            weights = ResNet50_Weights.IMAGENET1K_V1
            with download_timeout() as seconds:
                try:
                    state = weights.get_state_dict(progress=False, check_hash=True)
                except Exception as exc:  # no internet, no cache, stalled or corrupt download, ...
                    filename = weights.url.rsplit("/", 1)[-1]
                    why = f"no answer from the server in {seconds:g} s" if is_timeout(exc) else repr(exc)
                    raise RuntimeError(
                        "could not load the ImageNet weights of the 'resnet50' backbone "
                        f"(torchvision ResNet50_Weights.IMAGENET1K_V1, {weights.url}): {' '.join(why.split())}. "
                        "They download at run time, so this needs internet access or a cached copy "
                        f"at {torch.hub.get_dir()}/checkpoints/{filename}. Without internet, use the "
                        "offline backbone instead: --backbone effnet-lite0"
                    ) from exc
            net.load_state_dict(state, strict=True)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layer1, self.layer2, self.layer3, self.layer4 = (
            net.layer1,
            net.layer2,
            net.layer3,
            net.layer4,
        )
        self.decoder = NeMoResNetDecoder()
        self.out_channels = NeMoResNetDecoder.out_channels

    def early_modules(self, stages: int) -> list[nn.Module]:
        """The stem and the first ``stages`` residual layers."""
        return [self.stem] + [self.layer1, self.layer2, self.layer3, self.layer4][: max(0, stages)]

    def trunk_maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """layer2, layer3 and layer4 (strides 8, 16, 32; 512, 1024 and 2048 channels)."""
        x1 = self.layer2(self.layer1(self.stem(x)))
        x2 = self.layer3(x1)
        return x1, x2, self.layer4(x2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(*self.trunk_maps(x))
