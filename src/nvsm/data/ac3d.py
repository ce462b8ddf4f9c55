"""AC3D -> Wavefront OBJ (steps 1-3 of :func:`nvsm.data.assets.load_instance`): the AC3D file is
rewritten so that every (object, material, texture) triple gets a material of its own, texture
names are resolved and copied as PNG, Debian's ``assimp`` converts it, and ``trimesh`` loads one
:class:`~nvsm.data.asset_types.Part` per material (:func:`convert_ac3d`, :func:`load_parts`)."""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import re
import subprocess
import time
from pathlib import Path

import numpy as np
from PIL import Image

from nvsm.data.asset_cache import CACHE_VERSION, file_stamp, spec_json
from nvsm.data.asset_types import AssetError, AssetSpec, Material, Part
from nvsm.io import json_text

logger = logging.getLogger(__name__)


_TEXTURE_SUFFIXES = (".png", ".rgb", ".rgba", ".sgi", ".bw", ".jpg", ".jpeg", ".bmp", ".tga")


_MATERIAL_RE = re.compile(r'^MATERIAL\s+"([^"]*)"(.*)$')
_QUOTED_RE = re.compile(r'^\s*(\w+)\s+"(.*)"')


def convert_ac3d(spec: AssetSpec, work: Path, *, refresh: bool, timings: dict[str, float]) -> list[Material]:
    """Rewrite the AC3D file into ``work``, run assimp; reuse an up-to-date conversion."""
    table_file, obj = work / "materials.json", work / "model.obj"
    stamp = {"version": CACHE_VERSION, "source": file_stamp(spec.path), "spec": spec_json(spec)}
    if not refresh and table_file.is_file() and obj.is_file():
        try:
            saved = json.loads(table_file.read_text())
            if saved.get("stamp") == stamp:
                timings["convert"] = 0.0
                return [Material(**m) for m in saved["materials"]]
        except (ValueError, TypeError, KeyError):
            logger.debug("%s: unreadable %s, converting again", spec.name, table_file)
    t0 = time.perf_counter()
    table = _rewrite_ac(spec, work)
    timings["rewrite_ac"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    for stale in (obj, work / "model.mtl"):
        stale.unlink(missing_ok=True)
    try:
        result = subprocess.run(
            ["assimp", "export", "model.ac", "model.obj"], cwd=work, capture_output=True, text=True, timeout=300
        )
    except FileNotFoundError as error:
        raise AssetError(f"{spec.path}: the 'assimp' command is missing (apt-get install assimp-utils)") from error
    except subprocess.TimeoutExpired as error:
        raise AssetError(f"{spec.path}: assimp took longer than 300 s") from error
    if result.returncode != 0 or not obj.is_file():
        tail = (result.stdout + result.stderr).strip().splitlines()[-3:]
        raise AssetError(f"{spec.path}: assimp export failed (exit {result.returncode}): " + " | ".join(tail))
    timings["assimp"] = time.perf_counter() - t1
    table_file.write_text(json_text({"stamp": stamp, "materials": [dataclasses.asdict(m) for m in table]}, indent=1))
    return table


def _rewrite_ac(spec: AssetSpec, work: Path) -> list[Material]:
    """Copy the AC3D file to ``work/model.ac`` with one material per (object, mat, texture).

    AC3D attaches textures to objects, not materials, and assimp names every material it
    makes from the AC3D material name, so one AC3D material used under two textures would
    become two OBJ materials of one name. Giving each triple its own material keeps the
    link from OBJ geometry back to the object it came from (to drop wakes by name) and to
    its texture, which is resolved here and copied next to the OBJ as PNG.
    """
    try:
        lines = spec.path.read_text(encoding="latin-1").splitlines()
    except OSError as error:
        raise AssetError(f"{spec.path}: cannot read: {error}") from error
    if not lines or not lines[0].startswith("AC3D"):
        raise AssetError(f"{spec.path}: not an AC3D file (header {lines[:1]!r})")
    rewrite = _AcRewrite(spec, work, lines)
    try:
        rewrite.run()
    except (ValueError, IndexError) as error:
        raise AssetError(f"{spec.path}: cannot parse line {rewrite.i + 1}: {error}") from error
    table, source_materials = rewrite.table, rewrite.source_materials
    header = [lines[0]]
    for material in table:
        rest = source_materials[material.ac_material][3]
        header.append(f'MATERIAL "{material.name}"{rest}')
    if not table:  # keep assimp happy on models without surfaces
        header.append('MATERIAL "p0000" rgb 1 1 1 amb 1 1 1 emis 0 0 0 spec 0 0 0 shi 0 trans 0')
    (work / "model.ac").write_text("\n".join(header + rewrite.body) + "\n", encoding="latin-1")
    return table


class _AcRewrite:
    """One pass of :func:`_rewrite_ac` over an AC3D file's lines: the lines of the body to write
    (:attr:`body`), the materials made (:attr:`table`) and the file's own (:attr:`source_materials`).
    :meth:`run` reads line :attr:`i` onwards; each token's step may consume the lines that follow it."""

    def __init__(self, spec: AssetSpec, work: Path, lines: list[str]) -> None:
        self.spec, self.work, self.lines = spec, work, lines
        self.source_materials: list[tuple[str, tuple[float, float, float], float, str]] = []
        self.body: list[str] = []
        self.table: list[Material] = []
        self.index: dict[tuple[int, int, str | None], int] = {}
        self.textures: dict[str, str | None] = {}
        self.drop_obj = re.compile(spec.drop_objects) if spec.drop_objects else None
        self.drop_tex = re.compile(spec.drop_textures) if spec.drop_textures else None
        self.object_id, self.object_name, self.texture_name, self.seen_texture = -1, "", None, False
        self.texrep, self.texoff = (1.0, 1.0), (0.0, 0.0)
        self.i = 1

    def run(self) -> None:
        """Rewrite every line after the header.

        Raises:
            AssetError: ``MAT ... ENDMAT`` materials, or an object using a material the file lacks.
            ValueError, IndexError: a line that cannot be parsed (at line :attr:`i`).
        """
        steps = {
            "MATERIAL": self._material,
            "MAT": self._mat_block,
            "OBJECT": self._object,
            "name": self._name,
            "data": self._data,
            "texture": self._texture,
            "texrep": self._tex_transform,
            "texoff": self._tex_transform,
            "numvert": self._numvert,
            "refs": self._refs,
            "mat": self._mat,
        }
        while self.i < len(self.lines):
            line = self.lines[self.i]
            token = line.split(maxsplit=1)[0] if line.strip() else ""
            step = steps.get(token)
            if step is None:
                self.body.append(line)
            else:
                step(line)
            self.i += 1

    def _material(self, line: str) -> None:
        self.source_materials.append(_parse_material(line, self.spec.path))

    def _mat_block(self, line: str) -> None:
        raise AssetError(f"{self.spec.path}: AC3D 'MAT ... ENDMAT' materials are not supported")

    def _object(self, line: str) -> None:
        self.object_id, self.object_name, self.texture_name, self.seen_texture = self.object_id + 1, "", None, False
        self.texrep, self.texoff = (1.0, 1.0), (0.0, 0.0)
        self.body.append(line)

    def _name(self, line: str) -> None:
        match = _QUOTED_RE.match(line)
        self.object_name = match.group(2) if match else line.split(maxsplit=1)[-1]
        self.body.append(line)

    def _data(self, line: str) -> None:
        """Free text of the given length, possibly over several lines."""
        self.body.append(line)
        remaining = int(line.split()[1])
        while remaining > 0 and self.i + 1 < len(self.lines):
            self.i += 1
            self.body.append(self.lines[self.i])
            remaining -= len(self.lines[self.i]) + 1

    def _texture(self, line: str) -> None:
        if self.seen_texture:  # TORCS' .acc repeats it for extra texture units
            return
        self.seen_texture = True
        match = _QUOTED_RE.match(line)
        self.texture_name = match.group(2) if match else line.split()[1]
        if self.texture_name not in self.textures:
            self.textures[self.texture_name] = _copy_texture(
                self.texture_name, self.spec, self.work, len(self.textures)
            )
        local = self.textures[self.texture_name]
        if local is not None:
            self.body.append(f'texture "{local}"')

    def _tex_transform(self, line: str) -> None:
        """``texrep`` and ``texoff``: assimp keeps these out of the OBJ, so they are baked into the refs."""
        values = [float(v) for v in line.split()[1:3]]
        if line.split(maxsplit=1)[0] == "texrep":
            self.texrep = (values[0], values[1])
        else:
            self.texoff = (values[0], values[1])

    def _numvert(self, line: str) -> None:
        count = int(line.split()[1])
        self.body.extend(self.lines[self.i : self.i + count + 1])
        self.i += count

    def _refs(self, line: str) -> None:
        count = int(line.split()[1])
        self.body.append(line)
        for ref in self.lines[self.i + 1 : self.i + count + 1]:
            self.body.append(_transform_ref(ref, self.texrep, self.texoff))
        self.i += count

    def _mat(self, line: str) -> None:
        """The object's material: one of :attr:`table` per (object, AC3D material, texture)."""
        mat = int(line.split()[1])
        key = (self.object_id, mat, self.texture_name)
        if key not in self.index:
            if not 0 <= mat < len(self.source_materials):
                raise AssetError(
                    f"{self.spec.path}: object {self.object_name!r} uses material {mat} of {len(self.source_materials)}"
                )
            _, colour, transparency, _ = self.source_materials[mat]
            texture_name = self.texture_name
            dropped = bool(
                (self.drop_obj is not None and self.drop_obj.search(self.object_name))
                or (self.drop_tex is not None and texture_name and self.drop_tex.search(texture_name))
            )
            self.index[key] = len(self.table)
            self.table.append(
                Material(
                    name=f"p{len(self.table):04d}",
                    object=self.object_name,
                    colour=colour,
                    transparency=transparency,
                    texture=self.textures.get(texture_name or ""),
                    texture_source=texture_name,
                    dropped=dropped,
                    ac_material=mat,
                )
            )
        self.body.append(f"mat {self.index[key]}")


def _transform_ref(line: str, texrep: tuple[float, float], texoff: tuple[float, float]) -> str:
    """``index u v ...`` with AC3D's ``uv * texrep + texoff`` applied to the first UV pair."""
    if texrep == (1.0, 1.0) and texoff == (0.0, 0.0):
        return line
    words = line.split()
    if len(words) < 3:
        return line
    u = float(words[1]) * texrep[0] + texoff[0]
    v = float(words[2]) * texrep[1] + texoff[1]
    return " ".join([words[0], f"{u:.6g}", f"{v:.6g}", *words[3:]])


def _parse_material(line: str, path: Path) -> tuple[str, tuple[float, float, float], float, str]:
    match = _MATERIAL_RE.match(line)
    if not match:
        raise AssetError(f"{path}: cannot parse {line!r}")
    rest = match.group(2)
    words = rest.split()
    colour = (1.0, 1.0, 1.0)
    transparency = 0.0
    try:
        if "rgb" in words:
            k = words.index("rgb")
            colour = tuple(float(v) for v in words[k + 1 : k + 4])  # type: ignore[assignment]
        if "trans" in words:
            transparency = float(words[words.index("trans") + 1])
    except (ValueError, IndexError) as error:
        raise AssetError(f"{path}: cannot parse {line!r}") from error
    return match.group(1), colour, transparency, rest


def _copy_texture(name: str, spec: AssetSpec, work: Path, number: int) -> str | None:
    """Find the texture a model names, save it as PNG in ``work``; None if not found."""
    source = _find_texture(name, spec)
    if source is None:
        logger.warning("%s: texture %r not found; using the material colour", spec.path, name)
        return None
    local = f"tex{number:03d}_{re.sub(r'[^A-Za-z0-9_-]+', '_', source.stem)}.png"
    try:
        with Image.open(source) as image:
            image.convert("RGBA").save(work / local, compress_level=1)
    except (OSError, ValueError) as error:
        logger.warning("%s: cannot read texture %s (%s); using the material colour", spec.path, source, error)
        return None
    return local


def _find_texture(name: str, spec: AssetSpec) -> Path | None:
    clean = name.replace("\\", "/")
    base = clean.rsplit("/", 1)[-1]
    model_dir = spec.path.parent
    candidates: list[Path] = []
    if not clean.startswith("/") and ":" not in clean:
        candidates.append(model_dir / clean)
    candidates += [d / base for d in spec.texture_dirs] + [model_dir / base]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    # case-insensitive, and another image format of the same stem (.rgb shipped as .png)
    stem = Path(base).stem.lower()
    for folder in (*spec.texture_dirs, model_dir):
        if not folder.is_dir():
            continue
        best = None
        for entry in folder.iterdir():
            if entry.name.lower() == base.lower():
                return entry
            if entry.stem.lower() == stem and entry.suffix.lower() in _TEXTURE_SUFFIXES:
                best = best or entry
        if best is not None:
            return best
    if spec.texture_root is not None:
        found = _file_index(spec.texture_root).get(base.lower())
        if found:
            return found[0]
    return None


@functools.lru_cache(maxsize=8)
def _file_index(root: Path) -> dict[str, list[Path]]:
    """Image files below ``root`` by lower-case name."""
    index: dict[str, list[Path]] = {}
    for folder, _, files in os.walk(root):
        for name in files:
            if name.lower().endswith(_TEXTURE_SUFFIXES):
                index.setdefault(name.lower(), []).append(Path(folder) / name)
    for paths in index.values():
        paths.sort()
    return index


def load_parts(work: Path, table: list[Material], spec: AssetSpec) -> list[Part]:
    """Read ``work/model.obj`` with trimesh, one :class:`Part` per kept material."""
    import trimesh

    by_name = {m.name: m for m in table}
    try:
        scene = trimesh.load(work / "model.obj", force="scene", process=False)
    except Exception as error:  # trimesh raises many types on bad files
        raise AssetError(f"{spec.path}: trimesh cannot read the converted {work / 'model.obj'}: {error}") from error
    if not isinstance(scene, trimesh.Scene):
        raise AssetError(f"{spec.path}: trimesh read {work / 'model.obj'} as {type(scene)}")
    images: dict[str, Image.Image] = {}
    parts = []
    for geometry_name, geometry in scene.geometry.items():
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        visual = geometry.visual
        material_name = getattr(getattr(visual, "material", None), "name", None) or geometry_name
        material = by_name.get(material_name) or by_name.get(geometry_name.split("_")[0])
        if material is None:
            logger.warning("%s: geometry %r has no known material; kept as grey", spec.path, geometry_name)
            material = Material(geometry_name, geometry_name, (0.6, 0.6, 0.6), 0.0)
        if material.dropped or material.transparency > 0.9:
            logger.debug(
                "%s: dropped object %r (texture %r, transparency %.2f)",
                spec.name,
                material.object,
                material.texture_source,
                material.transparency,
            )
            continue
        uv = getattr(visual, "uv", None)
        image = None
        if material.texture is not None:
            if material.texture not in images:
                with Image.open(work / material.texture) as img:
                    images[material.texture] = img.convert("RGBA")
            image = images[material.texture]
            if uv is None or len(uv) != len(geometry.vertices):
                logger.info(
                    "%s: object %r has texture %r but no UVs; using its mean colour",
                    spec.path,
                    material.object,
                    material.texture_source,
                )
                uv = None
        parts.append(
            Part(
                vertices=np.asarray(geometry.vertices, dtype=np.float64),
                faces=np.asarray(geometry.faces, dtype=np.int64),
                uv=None if uv is None else np.asarray(uv, dtype=np.float64),
                image=image,
                image_key=material.texture,
                colour=material.colour,
                label=material.object,
            )
        )
    return parts


# ------------------------------------------------------------------ geometry clean-up
