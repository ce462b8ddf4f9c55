"""nvsm.data.card: the dataset card of the session's tiny dataset (its counts are known: 12 training
images at level 0, 3 test images at each of 4 levels) and a contact sheet's layout."""

from __future__ import annotations

import numpy as np
import pytest

from nvsm.data.card import contact_sheet, dataset_card
from nvsm.data.format import Dataset
from nvsm.data.procedural import procedural_instances


def test_card_counts_images_per_split_and_level(tiny_data):
    card = dataset_card(tiny_data).splitlines()
    ds = Dataset(tiny_data)
    n_inst = {s: len({r.instance for r in ds.split("car", s).records}) for s in ("train", "test")}
    assert card[0].startswith(f"Dataset `{tiny_data.name}`: source **procedural**, format v2")
    assert "**PROCEDURAL FALLBACK: parametric vehicles, not the rendered benchmark**" in card
    i = card.index("| category | split | instances | images | L0 | L1 | L2 | L3 |")
    assert card[i + 2 : i + 4] == [
        f"| car | test | {n_inst['test']} | 12 | 3 | 3 | 3 | 3 |",
        f"| car | train | {n_inst['train']} | 12 | 12 | 0 | 0 | 0 |",
    ]
    assert any(
        line.startswith("Crops car 64x168 (HxW), focal 750.0, distance 5 (+-10%), seed 1, scale 0.25") for line in card
    )
    models = [line for line in card if line.startswith("| car | procedural/")]
    assert len(models) == 12 and all("| 280 | none | MIT (generated) |" in line for line in models)  # 2 boxes, 4 wheels


def test_contact_sheet_layout():
    meshes = procedural_instances("car", n=2)
    pytest.importorskip("moderngl")
    sheet = contact_sheet(meshes, (40, 60), 150.0, azimuths_deg=(0, 90, 180))
    assert sheet.size == (3 * 60, 2 * (40 + 14) + 14)  # a column per azimuth, a labelled row per instance
    px = np.asarray(sheet).astype(int)
    tile = px[14 + 14 : 14 + 14 + 40, 0:60]  # first instance, azimuth 0, inside its grey frame
    assert (tile[0] == 200).all() and (tile[:, 0] == 200).all()
    # a car 1 long at distance 5 and focal 150 spans about 30 of the 60 pixels: its centre is drawn,
    # the tile's corners are the white background
    assert (tile[18:22, 28:32] != 255).any(axis=-1).all()
    assert (tile[1:4, 1:4] == 255).all() and (tile[-4:-1, -4:-1] == 255).all()
