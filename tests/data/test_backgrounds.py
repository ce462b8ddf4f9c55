"""Backgrounds are decoded once per process: the cache gives the same images and notices changed files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nvsm.data import backgrounds as bgs


@pytest.fixture
def photo_dirs(tmp_path, monkeypatch) -> list[Path]:
    """Two wallpapers (two sizes each: the larger file is used) and two MATE photos, small ones."""
    rng = np.random.default_rng(0)
    files = []
    for name, size in (("Alpha", (90, 60)), ("Beta", (40, 70))):
        d = tmp_path / "wallpapers" / name / "contents" / "images"
        d.mkdir(parents=True)
        Image.fromarray(rng.integers(0, 255, (10, 10, 3), dtype=np.uint8)).save(d / "10x10.png")
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(d / "big.png")
        files.append(d / "big.png")
    (tmp_path / "mate" / "nature").mkdir(parents=True)
    for name in ("a", "b"):
        p = tmp_path / "mate" / "nature" / f"{name}.jpg"
        Image.fromarray(rng.integers(0, 255, (50, 100, 3), dtype=np.uint8)).save(p, quality=90)
        files.append(p)
    monkeypatch.setattr(bgs, "WALLPAPER_DIR", tmp_path / "wallpapers")
    monkeypatch.setattr(bgs, "MATE_DIR", tmp_path / "mate")
    monkeypatch.setattr(bgs, "SKIMAGE_PHOTOS", ("astronaut",))
    bgs.clear_background_cache()
    yield files
    bgs.clear_background_cache()


def opens_counted(monkeypatch) -> list[str]:
    """Record every file the backgrounds module decodes."""
    opened: list[str] = []
    real_open = Image.open

    def counting_open(path, *args, **kwargs):
        opened.append(str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(bgs.Image, "open", counting_open)
    return opened


def same(a: list[bgs.Background], b: list[bgs.Background]) -> bool:
    return [x.name for x in a] == [x.name for x in b] and all(
        x.image.dtype == y.image.dtype and np.array_equal(x.image, y.image) for x, y in zip(a, b)
    )


def test_cache_serves_the_same_images(photo_dirs, monkeypatch):
    first = bgs.load_backgrounds(max_side=32)
    fresh = bgs.load_backgrounds(max_side=32, cache=False)  # decoded again, as before the cache
    names = [b.name for b in first]
    assert names[:4] == ["Alpha", "Beta", "a", "b"] and len(first) == len(fresh)
    assert [b.image.shape for b in first[:4]] == [(21, 32, 3), (32, 18, 3), (16, 32, 3), (16, 32, 3)]
    assert same(first, fresh) and all(first[i].image is not fresh[i].image for i in range(len(first)))
    opened = opens_counted(monkeypatch)
    again = bgs.load_backgrounds(max_side=32)
    assert opened == [] and same(again, first)  # nothing decoded: served from the cache
    assert all(x.image is y.image for x, y in zip(again, first)) and again is not first
    assert not any(b.image.flags.writeable for b in again)  # a caller cannot change what others get
    with pytest.raises(ValueError):
        again[0].image[0, 0, 0] = 1


def test_cache_notices_changed_files_and_sizes(photo_dirs, monkeypatch):
    ours = sorted(str(p) for p in photo_dirs)
    first = bgs.load_backgrounds(max_side=32)
    opened = opens_counted(monkeypatch)

    def decoded() -> list[str]:
        names = sorted(o for o in opened if o in ours)  # (scikit-image opens its sample too)
        opened.clear()
        return names

    bgs.load_backgrounds(max_side=48)  # another size: decoded again
    assert decoded() == ours
    first_again = bgs.load_backgrounds(max_side=32)  # one result kept: decoded again
    assert decoded() == ours and same(first_again, first)
    a = photo_dirs[2]
    Image.fromarray(np.zeros((50, 100, 3), np.uint8)).save(a, quality=90)
    st = a.stat()
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later modification time, whatever the clock
    changed = bgs.load_backgrounds(max_side=32)
    assert decoded() == ours and changed[2].name == "a" and changed[2].image.max() < 10
    assert not np.array_equal(changed[2].image, first[2].image) and same(changed[3:], first[3:])
