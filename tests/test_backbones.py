"""Tests for nvsm.backbones: registry, output contract, offline weights, no silent fallbacks.

No test touches the network: resnet50 is only built with pretrained=False, or with the weight
loader patched to fail like a machine without internet.
"""

from __future__ import annotations

import logging
import urllib.error

import pytest
import torch
import torch.nn.functional as F

import nvsm.backbones as bb
from nvsm.backbones import FeatureExtractor, build_backbone, list_backbones, register_backbone

BACKBONES = ["effnet-lite0", "resnet50"]


@pytest.fixture(scope="module")
def random_nets() -> dict[str, FeatureExtractor]:
    """Each registered backbone, randomly initialised (built once: resnet50 is ~80M params)."""
    torch.manual_seed(0)
    return {name: build_backbone(name, dim=32, pretrained=False) for name in BACKBONES}


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    """Fail loudly if anything tries to download (torch.hub uses urllib.request.urlopen)."""

    def refuse(*args, **kwargs):
        raise AssertionError("a test tried to access the network")

    monkeypatch.setattr("urllib.request.urlopen", refuse)


def test_registry_lists_both_backbones():
    names = list_backbones()
    assert names == sorted(names)
    assert set(BACKBONES) <= set(names)


def test_unknown_backbone_lists_known_ones():
    with pytest.raises(ValueError) as info:
        build_backbone("resnet18")
    msg = str(info.value)
    assert "resnet18" in msg
    for name in BACKBONES:
        assert name in msg


def test_register_duplicate_and_bad_dim():
    with pytest.raises(ValueError, match="already registered"):
        register_backbone("effnet-lite0")(lambda dim, pretrained: None)
    with pytest.raises(ValueError, match="dim"):
        build_backbone("effnet-lite0", dim=0, pretrained=False)


def test_register_custom_backbone(monkeypatch):
    monkeypatch.setattr(bb, "_REGISTRY", dict(bb._REGISTRY))

    @register_backbone("tiny-test")
    def _tiny(dim: int, pretrained: bool) -> FeatureExtractor:
        body = torch.nn.Conv2d(3, 4, kernel_size=8, stride=8)
        return FeatureExtractor(body, 4, dim, "tiny-test", pretrained, (0.5,) * 3, (0.5,) * 3)

    assert "tiny-test" in list_backbones()
    net = build_backbone("tiny-test", dim=5, pretrained=False)
    assert net(torch.rand(2, 3, 16, 24)).shape == (2, 5, 2, 3)


@pytest.mark.parametrize("name", BACKBONES)
def test_output_contract(random_nets, name):
    net = random_nets[name].eval()
    assert net.stride == 8 and net.dim == 32 and net.name == name and net.pretrained is False
    assert net.input_mean.shape == net.input_std.shape == (1, 3, 1, 1)
    b = 2 if name == "effnet-lite0" else 1  # resnet50's NeMo decoder is heavy on 2 CPU cores
    x = torch.rand(b, 3, 64, 96)
    with torch.no_grad():
        y = net(x)
    assert y.shape == (b, 32, 64 // 8, 96 // 8)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y.norm(dim=1), torch.ones(b, 8, 12), atol=1e-5, rtol=0)
    # multiples of 8 that are not multiples of 32 still give exactly H/8 x W/8
    with torch.no_grad():
        assert net(torch.rand(1, 3, 72, 40)).shape == (1, 32, 9, 5)


TRUNK_CHANNELS = {"effnet-lite0": (40, 112, 320), "resnet50": (512, 1024, 2048)}


@pytest.mark.parametrize("name", BACKBONES)
def test_pretrained_features_strides(random_nets, name):
    net = random_nets[name].eval()
    x = torch.rand(1, 3, 64, 96)
    c8, c16, c32 = TRUNK_CHANNELS[name]
    with torch.no_grad():
        maps = net.body.trunk_maps(net.normalize_input(x))
        default = net.pretrained_features(x)
        deep = net.pretrained_features(x, (16, 32))
        only8 = net.pretrained_features(x, (8,))
    assert [tuple(m.shape[1:]) for m in maps] == [(c8, 8, 12), (c16, 4, 6), (c32, 2, 3)]
    assert default.shape == (1, c8 + c16, 8, 12) and deep.shape == (1, c16 + c32, 8, 12)
    for y in (default, deep, only8):
        torch.testing.assert_close(y.norm(dim=1), torch.ones(1, 8, 12), atol=1e-5, rtol=0)
    # each part is normalised before concatenation: a single stride is the unit stride-8 map itself
    torch.testing.assert_close(only8, F.normalize(maps[0], dim=1), atol=1e-6, rtol=0)
    # (8, 16): both halves carry equal weight (norm 1/sqrt 2 each)
    torch.testing.assert_close(default[:, :c8].norm(dim=1), torch.full((1, 8, 12), 2**-0.5), atol=1e-5, rtol=0)


@pytest.mark.parametrize("strides", [(), (4,), (8, 8), (8, 64)])
def test_pretrained_features_bad_strides(random_nets, strides):
    with pytest.raises(ValueError, match="strides"):
        random_nets["effnet-lite0"].pretrained_features(torch.rand(1, 3, 64, 96), strides)


def test_input_normalisation_constants(random_nets):
    torch.testing.assert_close(random_nets["effnet-lite0"].input_mean.flatten(), torch.full((3,), 0.5))
    torch.testing.assert_close(random_nets["effnet-lite0"].input_std.flatten(), torch.full((3,), 0.5))
    torch.testing.assert_close(random_nets["resnet50"].input_mean.flatten(), torch.tensor(bb.IMAGENET_MEAN))
    torch.testing.assert_close(random_nets["resnet50"].input_std.flatten(), torch.tensor(bb.IMAGENET_STD))
    assert random_nets["resnet50"].body_channels == 256  # NeMo's decoder width


@pytest.mark.parametrize("shape", [(1, 3, 60, 96), (1, 3, 64, 90), (1, 3, 0, 8)])
def test_size_not_multiple_of_8_raises(random_nets, shape):
    with pytest.raises(ValueError, match="multiples of 8"):
        random_nets["effnet-lite0"](torch.rand(*shape))


def test_bad_input_shape_or_dtype_raises(random_nets):
    net = random_nets["effnet-lite0"]
    with pytest.raises(ValueError):
        net(torch.rand(3, 64, 64))
    with pytest.raises(ValueError):
        net(torch.rand(1, 1, 64, 64))
    with pytest.raises(ValueError, match="float"):
        net(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_pretrained_false_warns(caplog):
    with caplog.at_level(logging.WARNING, logger="nvsm.backbones"):
        build_backbone("effnet-lite0", dim=8, pretrained=False)
    assert any("pretrained=False" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("name", BACKBONES)
def test_same_head_in_train_and_eval(random_nets, name):
    """One code path: the eval output equals an explicit re-computation with the head's bias,
    and train mode differs from eval mode only through BatchNorm statistics."""
    net = random_nets[name]
    x = torch.rand(2, 3, 32, 48)
    net.eval()
    with torch.no_grad():
        y_eval = net(x)
        # way 2: NeMo's training path (gather per-cell vectors, Linear with bias, normalise)
        feats = net.forward_features(x)  # (B, C, h, w)
        vecs = feats.permute(0, 2, 3, 1).reshape(-1, feats.shape[1])
        lin = F.linear(vecs, net.head.weight.flatten(1), net.head.bias)
        y_gather = F.normalize(lin, dim=1).reshape(2, 4, 6, -1).permute(0, 3, 1, 2)
    torch.testing.assert_close(y_eval, y_gather, atol=1e-5, rtol=1e-4)
    assert net.head.bias is not None and net.head.bias.abs().sum() > 0

    # train mode with BN frozen (eval) gives the eval output: no other train/eval branch
    net.train()
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    with torch.no_grad():
        y_train = net(x)
    net.eval()
    torch.testing.assert_close(y_train, y_eval, atol=1e-6, rtol=0)


def test_gradients_reach_trunk_and_head(random_nets):
    net = random_nets["effnet-lite0"].train()
    y = net(torch.rand(2, 3, 64, 64))
    y[:, :, 1:].mul(y[:, :, :-1]).sum().backward()
    assert net.head.weight.grad is not None and net.head.weight.grad.abs().sum() > 0
    first = next(net.body.trunk.parameters())
    assert first.grad is not None and first.grad.abs().sum() > 0
    net.zero_grad(set_to_none=True)
    net.eval()


# ---------------------------------------------------------------------------------------------
# Pretrained weights
# ---------------------------------------------------------------------------------------------


def test_effnet_offline_weights_load():
    torch.manual_seed(0)
    net = build_backbone("effnet-lite0", dim=16, pretrained=True)
    assert net.pretrained is True and net.name == "effnet-lite0"
    ref = bb.efficientnet_lite0_imagenet_state_dict()
    trunk = net.body.trunk.state_dict()
    for key in ("conv_stem.weight", "blocks.0.0.conv_dw.weight", "blocks.6.0.bn3.running_var"):
        torch.testing.assert_close(trunk[key], ref[key], atol=0, rtol=0)
    net.eval()
    with torch.no_grad():
        y = net(torch.rand(1, 3, 64, 96))
    assert y.shape == (1, 16, 8, 12)


def test_positional_mapping_rejects_mismatch():
    a = {"x.weight": torch.zeros(2, 3), "x.bias": torch.zeros(2)}
    with pytest.raises(RuntimeError, match="tensor 0"):
        bb._map_by_position(a, {"y.weight": torch.zeros(3, 3), "y.bias": torch.zeros(2)})
    with pytest.raises(RuntimeError, match="tensor 0"):  # right shapes, wrong kind
        bb._map_by_position(a, {"y.bias": torch.zeros(2, 3), "y.weight": torch.zeros(2)})
    with pytest.raises(RuntimeError, match="by position"):
        bb._map_by_position(a, {"y.weight": torch.zeros(2, 3)})


def test_effnet_classifier_says_chelsea_is_a_cat():
    """Sanity check of the by-position weight mapping: skimage's chelsea photo -> a cat class."""
    skdata = pytest.importorskip("skimage.data")
    img = torch.from_numpy(skdata.chelsea().copy()).permute(2, 0, 1).float().div(255)[None]
    img = F.interpolate(img, size=(224, 224), mode="bilinear", align_corners=False, antialias=True)
    model = bb.efficientnet_lite0_classifier(pretrained=True)
    with torch.no_grad():
        logits = model((img - 0.5) / 0.5)
    top1 = int(logits.argmax(1))
    assert 281 <= top1 <= 285, f"top-1 class {top1} is not an ImageNet cat class (281-285)"
    # a random network would not single out cat classes among the top 5
    top5 = logits.topk(5, dim=1).indices.flatten().tolist()
    assert sum(281 <= c <= 285 for c in top5) >= 2


@pytest.mark.parametrize(
    "error",
    [
        urllib.error.URLError("[Errno -3] Temporary failure in name resolution"),
        OSError("Network is unreachable"),
    ],
)
def test_resnet50_without_internet_raises_clear_error(monkeypatch, error):
    """torchvision's weight loader fails as it does offline: a clear RuntimeError, no fallback."""
    import torchvision.models._api as tv_api

    calls = []

    def offline_loader(url, *args, **kwargs):
        calls.append(url)
        raise error

    monkeypatch.setattr(tv_api, "load_state_dict_from_url", offline_loader)
    with pytest.raises(RuntimeError) as info:
        build_backbone("resnet50", pretrained=True)
    msg = str(info.value)
    assert calls and calls[0].endswith(".pth")
    assert "internet" in msg and "cached" in msg
    assert "--backbone effnet-lite0" in msg
    assert isinstance(info.value.__cause__, type(error))


def test_resnet50_stalled_download_gives_up_after_the_timeout(tmp_path, monkeypatch):
    """A server that takes the connection and never answers (hung up after 3 s, so that code without
    a timeout fails instead of hanging): torchvision's download gives up after ``DOWNLOAD_TIMEOUT``
    seconds, with one line naming the URL, the cache path and the timeout."""
    import socket
    import threading
    import time

    import torch.hub
    import torchvision.models._api as tv_api

    from nvsm.io import downloads

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    guard = threading.Timer(3.0, server.close)
    guard.start()
    url = f"http://127.0.0.1:{server.getsockname()[1]}/resnet50-0676ba61.pth"
    real = torch.hub.load_state_dict_from_url
    monkeypatch.setattr(tv_api, "load_state_dict_from_url", lambda _url, *a, **k: real(url, *a, **k))
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setattr(downloads, "DOWNLOAD_TIMEOUT", 0.2)
    before = socket.getdefaulttimeout()
    start = time.monotonic()
    try:
        with pytest.raises(RuntimeError) as info:
            build_backbone("resnet50", pretrained=True)
    finally:
        guard.cancel()
        server.close()
    assert time.monotonic() - start < 2.0
    msg = str(info.value)
    assert "\n" not in msg and "0.2 s" in msg
    assert f"{tmp_path}/hub/checkpoints/resnet50-0676ba61.pth" in msg and "--backbone effnet-lite0" in msg
    assert socket.getdefaulttimeout() == before
