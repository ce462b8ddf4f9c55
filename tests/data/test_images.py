"""nvsm.data.images.PoseImages: random flips in the main process and in data-loader workers."""

import numpy as np
import torch
from test_format import picture, record

from nvsm.data.format import Dataset, DatasetWriter
from nvsm.data.images import PoseImages


def flips(data: PoseImages, num_workers: int, epochs: int = 1) -> list[list[bool]]:
    """Per epoch, whether each item (in index order) came mirrored: its image differs from the unflipped one."""
    plain = [data.image(i) for i in range(len(data))]
    out = []
    for _ in range(epochs):
        loader = torch.utils.data.DataLoader(data, batch_size=1, shuffle=False, num_workers=num_workers)
        row = []
        for img, _, _, idx in loader:
            row.append(not np.array_equal((img[0].permute(1, 2, 0).numpy() * 255).round(), plain[int(idx)]))
        out.append(row)
    return out


def test_flips_are_seeded_in_the_main_process_and_differ_between_workers_and_epochs(tmp_path):
    with DatasetWriter(tmp_path / "ds", source="synthetic") as w:
        for i in range(16):
            w.add(record(i), picture(i), split="train")
    split = Dataset(tmp_path / "ds").split("car", "train")
    # main process: one draw of default_rng(seed) per item read (what training has always done)
    expect = (np.random.default_rng(5).random(16) < 0.5).tolist()
    assert flips(PoseImages(split, split.records, flip=True, seed=5), 0) == [expect]
    # two workers, two epochs: items 0, 2, 4, ... come from worker 0 and 1, 3, 5, ... from worker 1
    torch.manual_seed(0)
    (e1, e2) = flips(PoseImages(split, split.records, flip=True, seed=5), 2, epochs=2)
    assert e1[0::2] != e1[1::2]  # the workers do not repeat each other's flips
    assert e1 != e2  # nor does an epoch repeat the one before
    torch.manual_seed(0)
    assert flips(PoseImages(split, split.records, flip=True, seed=5), 2, epochs=2) == [e1, e2]  # seeded
