"""The cache of converted meshes (:mod:`nvsm.data.assets`): finished meshes are kept as ``mesh.npz`` +
``texture.png`` + ``mesh.json`` keyed by the source files' stamps and the settings (:data:`CACHE_VERSION`)."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from nvsm.data.asset_types import AssetSpec, TexturedMesh
from nvsm.io import json_text

logger = logging.getLogger(__name__)


#: Bump when the processing changes so that stale cached meshes are rebuilt.
CACHE_VERSION = 2


def read_cached_mesh(work: Path, spec: AssetSpec, settings: dict[str, Any]) -> TexturedMesh | None:
    meta, arrays, texture = work / "mesh.json", work / "mesh.npz", work / "atlas.png"
    if not (meta.is_file() and arrays.is_file() and texture.is_file()):
        return None
    try:
        saved = json.loads(meta.read_text())
        if saved.get("settings") != settings:
            return None
        with np.load(arrays) as data:
            vertices, faces, uv = data["vertices"], data["faces"], data["uv"]
        with Image.open(texture) as image:
            atlas = image.convert("RGBA")
    except (OSError, ValueError, KeyError) as error:
        logger.debug("%s: unreadable cache in %s (%s)", spec.name, work, error)
        return None
    return TexturedMesh(
        vertices,
        faces,
        uv,
        atlas,
        spec,
        float(saved["native_scale"]),
        np.asarray(saved["native_center"], dtype=np.float32),
    )


def write_cached_mesh(work: Path, mesh: TexturedMesh, settings: dict[str, Any]) -> None:
    np.savez(work / "mesh.npz", vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv)
    mesh.texture.save(work / "atlas.png", compress_level=1)
    (work / "mesh.json").write_text(
        json_text(
            {
                "settings": settings,
                "native_scale": mesh.native_scale,
                "native_center": mesh.native_center.tolist(),
                "faces": len(mesh.faces),
            },
            indent=1,
        )
    )


def file_stamp(path: Path) -> list[Any]:
    stat = path.stat()
    return [str(path), stat.st_size, int(stat.st_mtime)]


def spec_json(spec: AssetSpec) -> dict[str, Any]:
    return {
        k: (
            str(v)
            if isinstance(v, Path)
            else [str(x) for x in v]
            if k == "texture_dirs"
            else [list(r) for r in v]
            if k == "native_to_canonical"
            else v
        )
        for k, v in dataclasses.asdict(spec).items()
    }
