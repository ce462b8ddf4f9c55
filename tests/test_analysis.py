"""The analyses on a pool with known answers: 36 views of a cuboid 10 degrees apart whose "features"
are the cuboid's known vertex features rendered at each view's true pose (an oracle extractor that
reads the view's index from its image). With such features, the synthesized view at an azimuth
offset retrieves exactly the pool view at that offset; the anchor itself is never retrieved."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

import nvsm.analysis
import nvsm.viz
from nvsm.analysis import matching_quality, overlay_figure, pca_figure, plot_matching
from nvsm.data.format import Annotation, Dataset, DatasetWriter
from nvsm.geometry import Camera, make_poses
from nvsm.mesh import make_cuboid
from nvsm.model import ModelConfig, PoseModel
from nvsm.render import render_features
from nvsm.viz import draw_cuboid

H, W, FOCAL, N = 64, 168, 750.0, 36
RANGES = ((-0.22, 0.22), (-0.5, 0.5), (0.0, 0.3))
ELEVATION = 0.2


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """``(split, mesh, camera, sigma, oracle)``: the pool on disk (image ``i`` has value ``i`` at pixel
    (0, 0)), the cuboid, the crop camera, its vertex features and the ``(N, D, H/8, W/8)`` oracle maps."""
    mesh = make_cuboid(*RANGES, n_vertices=400)
    crop = Camera(FOCAL, (H, W))
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 16, generator=g) * 3.0
    sigma = F.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)
    az = torch.arange(N) * math.radians(10)
    poses = make_poses(az, torch.full((N,), ELEVATION), torch.zeros(N), 5.0)
    ren = render_features(mesh.vertices, mesh.faces, sigma, poses, crop.for_stride(8), backend="torch")
    oracle = F.normalize(ren.features.permute(0, 3, 1, 2), dim=1)
    out = tmp_path_factory.mktemp("analysis") / "ds"
    rng = np.random.default_rng(0)
    with DatasetWriter(out, source="synthetic") as wr:
        for i in range(N):
            img = rng.integers(30, 200, (H, W, 3), dtype=np.uint8)
            img[0, 0] = i
            rec = Annotation(
                id=f"v{i:02d}",
                image="",
                category="car",
                azimuth=float(az[i]),
                elevation=ELEVATION,
                theta=0.0,
                distance=5.0,
                focal=FOCAL,
                principal=[W / 2, H / 2],
                bbox=[0.0, 0.0, W, H],
                height=H,
                width=W,
                instance="a",
                source="synthetic",
            )
            wr.add(rec, Image.fromarray(img), split="train")
    return Dataset(out).split("car", "train"), mesh, crop, sigma, oracle


def index_of(images: torch.Tensor) -> torch.Tensor:
    return (images[:, 0, 0, 0] * 255).round().long()


def test_matching_quality_known_answers(pool):
    split, mesh, crop, _, oracle = pool

    def noise(x):
        g = torch.Generator().manual_seed(1)
        return F.normalize(torch.randn(x.shape[0], 32, H // 8, W // 8, generator=g), dim=1)

    offsets = (-40, -20, -10, 0, 10, 20, 40)
    res = matching_quality(
        {"oracle": lambda x: oracle[index_of(x)], "noise": noise},
        split,
        mesh,
        crop,
        n_anchors=4,
        offsets_deg=offsets,
        top=1,
        progress=False,
    )
    assert res["offsets_deg"] == list(map(float, offsets)) and res["n_anchors"] == 4
    assert res["pool"] == N and res["top"] == 1
    # the view at the offset is in the pool and is found: error 0; at offset 0 the anchor itself is left
    # out, and the best other view is a neighbour 10 degrees away
    want = [10.0 if o == 0 else 0.0 for o in offsets]
    assert res["curves"]["oracle"] == pytest.approx(want, abs=1e-3)
    assert res["median_curves"]["oracle"] == pytest.approx(want, abs=1e-3)
    assert np.asarray(res["per_anchor"]["oracle"]).shape == (4, len(offsets))
    assert np.allclose(res["per_anchor"]["oracle"], [want] * 4, atol=1e-3)
    # features that know nothing retrieve views at random: far worse at every offset
    assert min(res["curves"]["noise"]) > 30.0
    # top-2 at offset +-10: the exact view (0) and the next best, the anchor's other neighbour or the anchor
    # itself excluded, 10 or 20 degrees away: a mean of at least 5
    top2 = matching_quality(
        {"oracle": lambda x: oracle[index_of(x)]},
        split,
        mesh,
        crop,
        n_anchors=4,
        offsets_deg=(10,),
        top=2,
        progress=False,
    )
    assert 5.0 - 1e-3 <= top2["curves"]["oracle"][0] <= 10.0 + 1e-3
    # anchors: seeded, distinct ids of the pool
    assert len(set(res["anchors"])) == 4 and set(res["anchors"]) <= {r.id for r in split.records}
    assert (
        matching_quality(
            {"o": lambda x: oracle[index_of(x)]}, split, mesh, crop, n_anchors=4, offsets_deg=(0,), progress=False
        )["anchors"]
        == res["anchors"]
    )
    # a pool too small for the retrieval is refused
    with pytest.raises(ValueError, match="too small for top-3"):
        matching_quality({"o": noise}, split, mesh, crop, records=split.records[:3], top=3, progress=False)
    path = plot_matching(res, split.root.parent / "plots" / "matching.png")
    assert path.is_file() and Image.open(path).format == "PNG"


@pytest.fixture
def grids(monkeypatch):
    """The tiles and titles the figures hand to ``save_grid`` (patched where the figures can find it)."""
    seen = []

    def spy(images, path, titles=None, cols=4, scale=2.0):
        seen.append((list(images), list(titles or []), cols))
        return path

    monkeypatch.setattr(nvsm.viz, "save_grid", spy)
    if hasattr(nvsm.analysis, "save_grid"):
        monkeypatch.setattr(nvsm.analysis, "save_grid", spy)
    return seen


class Oracle(torch.nn.Module):
    """A backbone whose feature map of a pool image is the oracle map of that view."""

    stride = 8

    def __init__(self, maps):
        super().__init__()
        self.maps = maps

    def forward(self, x):
        return self.maps[index_of(x)]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def test_pca_figure_colours_image_and_mesh_features_alike(pool, grids, tmp_path):
    split, mesh, _, sigma, oracle = pool
    model = PoseModel(ModelConfig("car", RANGES, (H, W), FOCAL, dim=32, n_vertices=400), pretrained=False)
    assert torch.equal(model.vertices, mesh.vertices)
    model.backbone = Oracle(oracle)
    model.memory.features.copy_(sigma)
    model.memory.count.fill_(1)
    recs = [split.records[3], split.records[20]]
    pca_figure(model, split, recs, tmp_path / "pca.png")
    ((tiles, titles, cols),) = grids
    assert cols == 3 and len(tiles) == 6 and titles[0] == "v03" and titles[3] == "v20"
    for k, r in enumerate(recs):
        crop, feat, mesh_tile = tiles[3 * k : 3 * k + 3]
        assert np.array_equal(crop, np.asarray(split.load_image(r)))
        assert feat.shape == mesh_tile.shape == (H, W, 3)  # 8 x 8 pixels a cell
        assert np.array_equal(feat[::8, ::8].repeat(8, 0).repeat(8, 1), feat)
        # the mesh features at the record's pose cover the object's cells, the rest is black
        cells = oracle[int(r.id[1:])].norm(dim=0) > 0
        drawn = mesh_tile[::8, ::8].any(-1)
        assert (drawn <= cells.numpy()).all() and drawn.sum() >= 0.9 * cells.sum()
        # the image's features are the mesh rendered at the pose: in the same PCA basis their colours
        # rise and fall together on the object (each call stretches its own range: ranks, not values)
        m = drawn
        for ch in range(3):
            assert spearman(feat[::8, ::8][m][:, ch], mesh_tile[::8, ::8][m][:, ch]) > 0.95, ch
    # the mesh tile is rendered at the record's pose (30 deg), not at another (120 deg: the box turned sideways)
    other = oracle[12].norm(dim=0) > 0
    assert (tiles[2][::8, ::8].any(-1) != other.numpy()).sum() > 20


def test_overlay_figure(pool, grids, tmp_path):
    split, _, _, _, _ = pool
    recs = [split.records[0], split.records[9]]
    r0, r9 = recs
    flipped = [r0.azimuth + math.pi, r0.elevation, r0.theta, r0.distance]  # seen from the other side: 180 deg
    preds = {"exact": {r0.id: r0.pose, r9.id: r9.pose}, "flipped": {r0.id: flipped}}

    def camera_fn(principal):
        return Camera(FOCAL, (H, W), principal)

    overlay_figure(split, recs, preds, RANGES, camera_fn, tmp_path / "o.png", cols=3)
    ((tiles, titles, cols),) = grids
    assert cols == 3
    assert titles == ["v00 ground truth", "exact: 0 deg", "flipped: 180 deg", "v09 ground truth", "exact: 0 deg"]
    img0 = split.load_image(r0)
    gt = np.asarray(draw_cuboid(img0, RANGES, r0.pose, camera_fn(torch.tensor(r0.principal)), colour=(255, 255, 255)))
    assert np.array_equal(tiles[0], gt)
    assert np.array_equal(tiles[2], np.asarray(draw_cuboid(img0, RANGES, flipped, camera_fn(None))))
    # a prediction equal to the ground truth draws the same box, in the prediction colour
    white = (tiles[0] == 255).all(-1) & ~(np.asarray(img0) == 255).all(-1)
    red = (tiles[1] == np.array([255, 40, 40])).all(-1)
    assert white.sum() > 50 and (white == red).mean() > 0.99
