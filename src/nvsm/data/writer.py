"""Writing a dataset atomically (:class:`DatasetWriter`) and the converters' common loop
(:func:`write_conversion`); the format is described in :mod:`nvsm.data.format`.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from nvsm.data.records import FORMAT_NAME, FORMAT_VERSION, SOURCES, Annotation, DatasetError, ErrorPolicy, check_name
from nvsm.io import (
    clean_temporaries,
    confined,
    json_text,
    process_alive,
)

log = logging.getLogger("nvsm.data.format")  # the logger of the module this came from: its name is in messages


SPLITS_DIR = "fewshot"
"""Folder of a dataset that holds few-shot split files (not part of the content hash)."""


def write_conversion(
    out: Path,
    source: str,
    generator: dict[str, Any],
    items,
    convert: Callable[[DatasetWriter, Any], None],
    errors: ErrorPolicy,
    counts: Counter,
    *,
    nothing_kept: str,
    overwrite: bool,
    progress: bool,
    unit: str,
    root: Path | None = None,
) -> Path:
    """The converters' common loop: ``convert(writer, item)`` for every item into one atomic
    :class:`DatasetWriter`, bad items handled by ``errors``; stops with ``nothing_kept`` when
    ``counts["kept"]`` stays 0, and records ``counts`` in the generator metadata. With ``root`` (the
    source folder), ``convert`` reads only regular files inside it (:func:`nvsm.io.confined`)."""
    from tqdm import tqdm

    with (
        DatasetWriter(out, source=source, generator=generator, overwrite=overwrite, image_format="jpg") as writer,
        confined(root) if root is not None else contextlib.nullcontext(),
    ):
        for item in tqdm(items, desc=source, unit=unit, disable=not progress):
            try:
                convert(writer, item)
            except DatasetError as exc:
                errors.caught(exc)
        if counts["kept"] == 0:
            raise DatasetError(nothing_kept)
        counts["skipped_errors"] = len(errors.skipped)
        generator["counts"] = dict(sorted(counts.items()))
    log.info("%s: %s", source, ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return out


def hash_tree(root: Path) -> str:
    """SHA-256 over every file below ``root`` except ``dataset.json`` and few-shot split files."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and p.name != "dataset.json" and rel.parts[0] != SPLITS_DIR:
            h.update(str(rel).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


class DatasetWriter:
    """Write a dataset atomically.

    Usage::

        with DatasetWriter(out, source="synthetic", generator={...}) as w:
            w.add(record, image, mask=None, split="train")

    Records are written under ``<tmp>/<category>/<split>/`` and the temporary folder replaces ``out``
    only when the block finishes without an exception (an existing ``out`` is kept until then and
    replaced only with ``overwrite=True``).

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """

    def __init__(
        self,
        out: str | Path,
        source: str,
        generator: dict[str, Any] | None = None,
        overwrite: bool = False,
        image_format: str = "png",
    ):
        self.out = Path(out)
        self.restore_moved_aside(self.out)
        self.check_target(self.out, overwrite)
        if source not in SOURCES:
            raise ValueError(f"source: must be one of {SOURCES}, got {source!r}")
        self.source = source
        self.generator = generator or {}
        self.overwrite = overwrite
        self.image_format = image_format
        self.tmp = self.out.parent / f".{self.out.name}.tmp-{os.getpid()}"
        self._records: dict[tuple[str, str], list[Annotation]] = {}

    @staticmethod
    def restore_moved_aside(out: Path) -> None:
        """Put back the dataset a writer killed between its two renames had moved aside
        (``.NAME.old-PID`` of a process that no longer runs, with ``out`` missing)."""
        if out.exists():
            return
        for old in sorted(out.parent.glob(f".{out.name}.old-*")):
            pid = old.name.rsplit("-", 1)[-1]
            if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
                old.rename(out)
                log.warning("%s: restored the dataset a killed writer had moved aside", out)
                return

    @staticmethod
    def check_target(out: str | Path, overwrite: bool = False) -> None:
        """Refuse ``out`` before any work when the writer would refuse it.

        Raises:
            DatasetError: ``out`` is a file.
            FileExistsError: ``out`` exists and ``overwrite`` is false.
        """
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise DatasetError(f"{out}: is a file, not a dataset folder; choose another --out")
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")

    def __enter__(self) -> DatasetWriter:
        clean_temporaries(self.out.parent, (self.out.name,))  # what a killed writer left beside out
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        return self

    def add(self, rec: Annotation, image, split: str, mask=None) -> Annotation:
        """Write one image (a ``PIL.Image``), its optional mask (``PIL.Image`` mode ``L``) and record."""
        where = f"record {rec.id!r}"
        check_name(rec.id, "record id", where)
        check_name(rec.category, "category", where)
        check_name(split, "split", where)
        folder = self.tmp / rec.category / split
        (folder / "images").mkdir(parents=True, exist_ok=True)
        ext = self.image_format
        rec.image = f"images/{rec.id}.{ext}"
        kw = {"quality": 95} if ext in ("jpg", "jpeg") else {}
        image.save(folder / rec.image, **kw)
        if mask is not None:
            (folder / "masks").mkdir(exist_ok=True)
            rec.mask = f"masks/{rec.id}.png"
            mask.save(folder / rec.mask)
        rec.validate(f"record {rec.id}")
        self._records.setdefault((rec.category, split), []).append(rec)
        return rec

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            log.info("%s: dataset not written (%s)", self.out, type(exc).__name__)  # the error itself says why
            return
        cats: dict[str, Any] = {}
        for (cat, split), recs in sorted(self._records.items()):
            recs.sort(key=lambda r: r.id)
            ids = [r.id for r in recs]
            if len(set(ids)) != len(ids):
                shutil.rmtree(self.tmp, ignore_errors=True)
                raise DatasetError(f"{cat}/{split}: duplicate record ids")
            with (self.tmp / cat / split / "annotations.jsonl").open("w") as fh:
                for r in recs:
                    fh.write(r.to_json() + "\n")
            levels: dict[str, int] = {}
            for r in recs:
                levels[str(r.occlusion_level)] = levels.get(str(r.occlusion_level), 0) + 1
            cats.setdefault(cat, {"splits": {}})["splits"][split] = {
                "images": len(recs),
                "instances": len({r.instance for r in recs}),
                "occlusion_levels": levels,
                "labels": dict(sorted(Counter(r.label for r in recs).items())),
            }
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "source": self.source,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "categories": cats,
            "generator": self.generator,
            "content_sha256": hash_tree(self.tmp),
        }
        (self.tmp / "dataset.json").write_text(json_text(meta, indent=2, sort_keys=True) + "\n")
        if self.out.exists():
            old = self.out.parent / f".{self.out.name}.old-{os.getpid()}"
            self.out.rename(old)
            self.tmp.rename(self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.tmp.rename(self.out)
        log.info(
            "wrote dataset %s (%s)",
            self.out,
            ", ".join(f"{c}: {sum(s['images'] for s in v['splits'].values())} images" for c, v in cats.items()),
        )
