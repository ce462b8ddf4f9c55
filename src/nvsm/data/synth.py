"""The rendered benchmark: ``nvsm data synth``.

Real 3D vehicle models made by others (Debian game data, :mod:`nvsm.data.assets`) are rendered
headless with moderngl on EGL, textured and lit (random light direction and intensity), composited
on random crops of natural photos (:mod:`nvsm.data.backgrounds`), with the object placed exactly as
NeMo's crop normalisation expects: distance 5 (jittered), focal ``3000 * scale``, principal point at
the crop centre (jittered), crop size per category scaled by ``scale``.

* **Poses** like PASCAL3D+'s: azimuth uniform on ``[0, 2 pi)``, elevation mostly in -10..40 degrees
  (a normal of mean 12 and s.d. 12 degrees, clipped to -15..60), small in-plane rotation (s.d. 5
  degrees, clipped to 15).
* **Splits by instance**: a seeded quarter of each category's instances (at least 3) only appear in
  ``test``; train and test backgrounds are disjoint photos too.
* **Occlusion levels** (OccludedPASCAL3D+): every test image exists at L0 (none) and, with the same
  object, pose and background, at L1 20-40%, L2 40-60%, L3 60-80% of the object's area covered by
  pasted occluders (cut-outs of other rendered vehicles and texture patches from held-out photos),
  the covered fraction measured from the rendered masks and stored per image.
* **Deterministic**: each image draws from its own ``numpy`` generator seeded by
  ``(seed, category, split, index)``; the manifest (``dataset.json``) records the settings, the asset
  packages and versions, the instances of each split, the cuboid ranges (99% coverage of the
  instances' vertices) and a content hash.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import subprocess
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from nvsm.data import assets as A
from nvsm.data import realism as R
from nvsm.data.backgrounds import APT_PACKAGES as BG_PACKAGES
from nvsm.data.backgrounds import Background, load_backgrounds, random_crop, split_backgrounds
from nvsm.data.car_models import (
    DEFAULT_CAR_MODELS,
    check_sources,
    debian_car_packages,
    list_car_models,
    model_card,
    parse_car_models,
    split_by_source,
)
from nvsm.data.format import Annotation, DatasetWriter
from nvsm.data.lamps import add_lamps
from nvsm.data.procedural import procedural_instances
from nvsm.geometry import CANONICAL_DISTANCE, CANONICAL_FOCAL
from nvsm.mesh import cuboid_dimensions_from_points
from nvsm.render.raster_gl import preload_triton

log = logging.getLogger(__name__)

SYNTH_CROPS: dict[str, tuple[int, int]] = {"car": (256, 672), "aeroplane": (384, 672), "boat": (320, 672)}
"""Crop ``(H, W)`` per rendered category at scale 1 (NeMo's car crop; the others fit these models)."""

OCCLUSION_RANGES: dict[int, tuple[float, float]] = {0: (0.0, 0.0), 1: (0.2, 0.4), 2: (0.4, 0.6), 3: (0.6, 0.8)}


@dataclass
class SynthConfig:
    """Settings of the rendered benchmark (every field is recorded in the manifest)."""

    categories: tuple[str, ...] = ("car", "aeroplane", "boat")
    n_train: int = 600
    """Training images per category (the unlabelled pool from which labelled subsets are drawn)."""
    n_test: int = 200
    """Test images per category, each at every occlusion level."""
    scale: float = 0.5
    """Crop scale: 1 gives NeMo's crops (car 256x672, focal 3000); 0.5 halves both, for CPU work."""
    seed: int = 0
    occlusion_levels: tuple[int, ...] = (0, 1, 2, 3)
    test_instance_fraction: float = 0.25
    max_instances: int = 48
    """At most this many instances per category (a seeded choice), to bound build time."""
    elevation_mean_deg: float = 12.0
    elevation_std_deg: float = 12.0
    elevation_range_deg: tuple[float, float] = (-15.0, 60.0)
    theta_std_deg: float = 5.0
    theta_max_deg: float = 15.0
    distance_jitter: float = 0.1
    """Distance uniform in ``5 * [1 - j, 1 + j]``."""
    principal_jitter: float = 0.03
    """Principal point offset uniform in ``+-j * (W, H)`` around the crop centre."""
    supersample: int = 2
    procedural: bool = False
    """Use parametric vehicles instead of the Debian models (a fallback, never the benchmark)."""
    image_format: str = "jpg"
    body_colour_jitter: float = 0.0
    """Photometric realism options (ours; 0 = off, the benchmark as before): rotate the hue of the
    rendered vehicle by up to this fraction of the colour circle (uniform in ``[-j, j]``) and scale
    its saturation by ``U(1 - j, 1 + j)``, so body colours are not only the models' own liveries."""
    blur_max: float = 0.0
    """Gaussian blur of the whole image with sigma ``U(0, blur_max)`` pixels (defocus, motion)."""
    noise_max: float = 0.0
    """Gaussian sensor noise with a standard deviation ``U(0, noise_max)`` (in 0-255 units)."""
    jpeg_quality_min: int | None = None
    """Re-encode each image as JPEG at a quality ``U(jpeg_quality_min, 95)`` before it is stored."""
    lamps: bool = False
    """Cars only: red tail lamps and pale head lamps on every car model (:mod:`nvsm.data.lamps`),
    the front/back cue of real cars that the models' liveries often lack."""
    car_models: tuple[str, ...] = DEFAULT_CAR_MODELS
    """Cars only: the car-model sources (:mod:`nvsm.data.car_models`): ``torcs`` (the benchmark),
    ``metadrive``, ``smarts``, ``folder:PATH`` (Kenney and OpenMATERIAL), ``trigger-rally`` (the
    renders of unseen car models, never for training)."""
    # Renders that transfer (:mod:`nvsm.data.realism`; every default: off, the benchmark as it was).
    body_paint: float = 0.0
    """Share of images whose body is repainted in a real car paint colour (lamps, glass kept)."""
    body_hsv_jitter: float = 0.0
    """Else the body's own livery: hue ``U(-j, j)`` of the circle, saturation and value scaled."""
    body_pattern: float = 0.0
    """Share of images whose body gets a random two-colour procedural pattern."""
    specular_max: float = 0.0
    """Metallic-like highlight strength ``U(0, specular_max)`` (0: matte, as before)."""
    lighting: str = "default"
    """``default`` (:func:`sample_light`) or ``wide`` (:func:`nvsm.data.realism.sample_wide_light`)."""
    background_dir: str | None = None
    """A folder of street photos (or KITTI-style ``image_2/`` + ``label_2/``: crops avoid the boxes)."""
    background_share: float = 1.0
    """With ``background_dir``: the share of images on its photos (the rest: the default photos)."""
    elevation_dist: str = "normal"
    """``normal`` (the ``elevation_*`` fields) or ``street`` (80% in 0-20 degrees, 20% in 20-40)."""
    stretch_max: float = 0.0
    """Per-image stretch of the model's width, length and height, each ``U(1 - s, 1 + s)``."""

    def crop(self, category: str) -> tuple[int, int]:
        h, w = SYNTH_CROPS[category]
        return (max(8, int(round(h * self.scale / 8)) * 8), max(8, int(round(w * self.scale / 8)) * 8))


# ------------------------------------------------------------------------------------ renderer

_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
in vec3 in_position;
in vec2 in_uv;
out vec2 uv;
out vec3 cam_position;
void main() {
    uv = in_uv;
    cam_position = (view * vec4(in_position, 1.0)).xyz;
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""

_FS = """
#version 330
uniform sampler2D atlas;
uniform vec3 light_dir;
uniform float ambient;
uniform float intensity;
uniform float specular;
uniform float shininess;
in vec2 uv;
in vec3 cam_position;
out vec4 colour;
void main() {
    vec4 albedo = texture(atlas, uv);
    if (albedo.a < 0.5) discard;
    vec3 normal = normalize(cross(dFdx(cam_position), dFdy(cam_position)));
    float lambert = abs(dot(normal, normalize(light_dir)));
    vec3 c = albedo.rgb * min(1.0, intensity * (ambient + (1.0 - ambient) * lambert));
    if (specular > 0.0) {  // metallic-like Blinn-Phong highlight (off: the matte shading as before)
        vec3 v = normalize(-cam_position);
        vec3 hv = normalize(normalize(light_dir) + v);
        c = min(c + specular * intensity * pow(abs(dot(normal, hv)), shininess), vec3(1.0));
    }
    colour = vec4(c, 1.0);
}
"""


def _rot_x(p: float) -> np.ndarray:
    c, s = math.cos(p), math.sin(p)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(p: float) -> np.ndarray:
    c, s = math.cos(p), math.sin(p)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def gl_projection(
    focal: float, width: int, height: int, px: float, py: float, near: float = 0.1, far: float = 100.0
) -> np.ndarray:
    """OpenGL clip matrix reproducing ``u = px + f X/(-Z)``, ``v = py - f Y/(-Z)`` (rows read top-down)."""
    return np.array(
        [
            [2 * focal / width, 0, 1 - 2 * px / width, 0],
            [0, 2 * focal / height, 2 * py / height - 1, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ]
    )


class MeshRenderer:
    """Textured, lit rendering of :class:`~nvsm.data.assets.TexturedMesh` objects (moderngl, EGL).

    ``render`` returns an RGBA image whose alpha is the object's coverage (antialiased by
    supersampling), with the PASCAL3D+ camera of :mod:`nvsm.geometry`.
    """

    def __init__(self, size: tuple[int, int], supersample: int = 2) -> None:
        preload_triton()
        import moderngl  # optional (the GL renderer); imported on use so that the CPU paths never load it

        self.size = size
        self.ss = int(supersample)
        h, w = size
        self.ctx = moderngl.create_standalone_context(backend="egl")
        self.prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.fbo = self.ctx.framebuffer(
            color_attachments=[self.ctx.renderbuffer((w * self.ss, h * self.ss), 4)],
            depth_attachment=self.ctx.depth_renderbuffer((w * self.ss, h * self.ss)),
        )
        self._cache: dict[int, Any] = {}
        self._retextured: set[int] = set()  # cache keys whose GL texture holds a per-image atlas
        self._mgl = moderngl

    def _upload(self, mesh: A.TexturedMesh):
        key = id(mesh)
        if key not in self._cache:
            data = np.concatenate([mesh.vertices, mesh.uv], axis=1).astype("f4")
            vbo = self.ctx.buffer(data.tobytes())
            ibo = self.ctx.buffer(mesh.faces.astype("i4").tobytes())
            vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 2f", "in_position", "in_uv")], index_buffer=ibo)
            img = mesh.texture.convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
            tex = self.ctx.texture(img.size, 4, img.tobytes())
            tex.build_mipmaps()
            self._cache[key] = (vao, tex, mesh)  # keep the mesh alive so id() stays unique
        return self._cache[key]

    def render(
        self,
        mesh: A.TexturedMesh,
        pose: Sequence[float],
        focal: float,
        principal: Sequence[float],
        light_dir: Sequence[float] = (-0.3, 0.5, 1.0),
        ambient: float = 0.35,
        intensity: float = 1.0,
        specular: float = 0.0,
        shininess: float = 32.0,
        stretch: Sequence[float] | None = None,
        texture: Image.Image | None = None,
    ) -> np.ndarray:
        """``(H, W, 4)`` uint8 RGBA; ``pose = (azimuth, elevation, theta, distance)`` in radians;
        ``focal`` and ``principal = (u, v)`` in output pixels; ``stretch``: per-axis factors of the
        object frame; ``texture``: an atlas of the mesh's texture size used for this render only."""
        a, e, t, d = (float(x) for x in pose)
        rot = _rot_z(t) @ _rot_x(e - math.pi / 2) @ _rot_z(-a)
        centre = d * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
        view = np.eye(4)
        view[:3, :3], view[:3, 3] = rot, -rot @ centre
        if stretch is not None:
            view[:3, :3] = rot @ np.diag(np.asarray(stretch, dtype=np.float64))
        h, w = self.size
        ss = self.ss
        proj = gl_projection(focal * ss, w * ss, h * ss, principal[0] * ss, principal[1] * ss)
        with self.ctx:  # this context must be current (other moderngl contexts may exist)
            return self._draw(mesh, proj, view, light_dir, ambient, intensity, specular, shininess, texture)

    def _draw(self, mesh, proj, view, light_dir, ambient, intensity, specular, shininess, texture) -> np.ndarray:
        h, w = self.size
        ss = self.ss
        vao, tex, _ = self._upload(mesh)
        if texture is not None or id(mesh) in self._retextured:
            img = (texture or mesh.texture).convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
            tex.write(img.tobytes())
            tex.build_mipmaps()
            (self._retextured.add if texture is not None else self._retextured.discard)(id(mesh))
        self.fbo.use()
        self.ctx.enable(self._mgl.DEPTH_TEST)
        self.ctx.disable(self._mgl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        tex.use(0)
        self.prog["atlas"].value = 0
        self.prog["mvp"].write((proj @ view).T.astype("f4").tobytes())
        self.prog["view"].write(view.T.astype("f4").tobytes())
        self.prog["light_dir"].value = tuple(float(x) for x in light_dir)
        self.prog["ambient"].value = float(ambient)
        self.prog["intensity"].value = float(intensity)
        self.prog["specular"].value = float(specular)
        self.prog["shininess"].value = float(shininess)
        vao.render(self._mgl.TRIANGLES)
        px = np.frombuffer(self.fbo.read(components=4), dtype=np.uint8).reshape(h * ss, w * ss, 4)[::-1]
        if ss > 1:  # box-filter down: premultiplied colour (background is transparent black)
            px = px.reshape(h, ss, w, ss, 4).astype(np.float32).mean((1, 3))
            return np.clip(np.rint(px), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(px)


def jitter_body_colour(rgba: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """Premultiplied ``(H, W, 4)`` render with its hue rotated by ``U(-amount, amount)`` of the circle
    and its saturation scaled by ``U(1 - amount, 1 + amount)`` (alpha and brightness kept)."""
    if amount <= 0:
        return rgba
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = np.where(a > 0, rgba[..., :3].astype(np.float32) / np.maximum(a, 1e-6), 0.0)
    hsv = np.asarray(Image.fromarray(np.clip(np.rint(rgb), 0, 255).astype(np.uint8)).convert("HSV"), dtype=np.float32)
    hsv[..., 0] = np.mod(hsv[..., 0] + 255.0 * rng.uniform(-amount, amount), 255.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - amount, 1 + amount), 0, 255)
    out = np.asarray(Image.fromarray(np.rint(hsv).astype(np.uint8), "HSV").convert("RGB"), dtype=np.float32) * a
    return np.concatenate([np.clip(np.rint(out), 0, 255).astype(np.uint8), rgba[..., 3:4]], axis=-1)


def degrade(image: np.ndarray, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """Blur, sensor noise and JPEG re-encoding of an ``(H, W, 3)`` uint8 image as ``cfg`` asks
    (:class:`SynthConfig`'s ``blur_max``, ``noise_max``, ``jpeg_quality_min``; all off by default)."""
    import io

    from PIL import ImageFilter

    img = image
    if cfg.blur_max > 0:
        img = np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(float(rng.uniform(0, cfg.blur_max)))))
    if cfg.noise_max > 0:
        noisy = img.astype(np.float32) + rng.normal(0.0, float(rng.uniform(0, cfg.noise_max)), img.shape)
        img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if cfg.jpeg_quality_min is not None:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=int(rng.integers(cfg.jpeg_quality_min, 96)))
        img = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return img


def composite(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Premultiplied ``rgba`` over an ``(H, W, 3)`` background."""
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    out = rgba[..., :3].astype(np.float32) + (1.0 - a) * background.astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------ sampling


def _rng(seed: int, *keys: Any) -> np.random.Generator:
    return np.random.default_rng([seed] + [zlib.crc32(str(k).encode()) for k in keys])


def sample_pose(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """``(azimuth, elevation, theta, distance)`` radians, PASCAL3D+-like (see the module docstring)."""
    az = rng.uniform(0, 2 * math.pi)
    lo, hi = cfg.elevation_range_deg
    el = math.radians(float(np.clip(rng.normal(cfg.elevation_mean_deg, cfg.elevation_std_deg), lo, hi)))
    th = math.radians(float(np.clip(rng.normal(0.0, cfg.theta_std_deg), -cfg.theta_max_deg, cfg.theta_max_deg)))
    d = CANONICAL_DISTANCE * rng.uniform(1 - cfg.distance_jitter, 1 + cfg.distance_jitter)
    return np.array([az, el, th, d])


def sample_light(rng: np.random.Generator) -> dict[str, Any]:
    """A random light toward the camera side (camera frame), random ambient and intensity."""
    v = rng.normal(size=3)
    v[2] = abs(v[2]) + 0.3
    v[1] = abs(v[1])  # mostly from above
    return {
        "light_dir": (v / np.linalg.norm(v)).tolist(),
        "ambient": float(rng.uniform(0.25, 0.5)),
        "intensity": float(rng.uniform(0.75, 1.25)),
    }


def _ellipse_mask(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    cy, cx = h / 2, w / 2
    ang = rng.uniform(0, math.pi)
    x, y = xx - cx, yy - cy
    xr, yr = x * math.cos(ang) + y * math.sin(ang), -x * math.sin(ang) + y * math.cos(ang)
    return (xr / (w / 2)) ** 2 + (yr / (h / 2)) ** 2 <= 1.0


def occlude(
    image: np.ndarray,
    object_mask: np.ndarray,
    level: int,
    rng: np.random.Generator,
    cutouts: Sequence[np.ndarray],
    textures: Sequence[Background],
    max_tries: int = 200,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Paste occluders until the covered fraction of ``object_mask`` lies in the level's range.

    Args:
        image: ``(H, W, 3)`` uint8 composited image.
        object_mask: ``(H, W)`` bool, the object's visible pixels before occlusion.
        level: 1, 2 or 3 (:data:`OCCLUSION_RANGES`).
        cutouts: premultiplied RGBA renders of other vehicles, used as occluders.
        textures: photos from which elliptic texture patches are cut.

    Returns:
        ``(occluded image, covered fraction, occluder mask)``.

    Raises:
        RuntimeError: no arrangement reached the range within ``max_tries`` attempts.
    """
    lo, hi = OCCLUSION_RANGES[level]
    h, w = object_mask.shape
    area = object_mask.sum()
    ys, xs = np.nonzero(object_mask)
    if area == 0:
        raise RuntimeError("object not visible: cannot occlude")
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    bh, bw = y1 - y0, x1 - x0
    for _ in range(max_tries):
        out = image.astype(np.float32).copy()
        occ = np.zeros((h, w), bool)
        for _k in range(8):
            # an occluder sized relative to the object box, centred inside it
            sh = int(np.clip(rng.uniform(0.3, 0.9) * bh, 4, h))
            sw = int(np.clip(rng.uniform(0.2, 0.6) * bw, 4, w))
            cy = int(rng.uniform(y0, y1))
            cx = int(rng.uniform(x0, x1))
            top, left = cy - sh // 2, cx - sw // 2
            if cutouts and rng.random() < 0.5:
                c = cutouts[int(rng.integers(len(cutouts)))]
                patch = np.asarray(Image.fromarray(c).resize((sw, sh), Image.Resampling.BILINEAR))
                alpha = patch[..., 3].astype(np.float32) / 255.0
                rgb = patch[..., :3].astype(np.float32)  # premultiplied
                m = alpha > 0.5
            else:
                t = textures[int(rng.integers(len(textures)))]
                rgb = random_crop(t, (sh, sw), rng).astype(np.float32)
                m = _ellipse_mask(sh, sw, rng)
                alpha = m.astype(np.float32)
                rgb = rgb * alpha[..., None]
            # clip the patch to the image
            ty0, tx0 = max(0, top), max(0, left)
            ty1, tx1 = min(h, top + sh), min(w, left + sw)
            if ty1 <= ty0 or tx1 <= tx0:
                continue
            py0, px0 = ty0 - top, tx0 - left
            sl = (slice(ty0, ty1), slice(tx0, tx1))
            ps = (slice(py0, py0 + ty1 - ty0), slice(px0, px0 + tx1 - tx0))
            a = alpha[ps][..., None]
            out[sl] = rgb[ps] + (1 - a) * out[sl]
            occ[sl] |= m[ps]
            frac = float((occ & object_mask).sum() / area)
            if frac > hi:
                break
            if frac >= lo:
                return np.clip(np.rint(out), 0, 255).astype(np.uint8), frac, occ
    raise RuntimeError(f"could not reach occlusion level {level} ({lo:.0%}-{hi:.0%}) in {max_tries} tries")


# ------------------------------------------------------------------------------------ the build


def debian_package_versions(packages: Sequence[str]) -> dict[str, str | None]:
    """Installed versions of Debian packages (``None`` where not installed or no dpkg)."""
    out: dict[str, str | None] = {}
    for p in packages:
        try:
            r = subprocess.run(["dpkg-query", "-W", "-f=${Version}", p], capture_output=True, text=True, timeout=20)
            out[p] = r.stdout.strip() or None if r.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            out[p] = None
    return out


def load_instances(category: str, cfg: SynthConfig, cache_dir: Path | None = None) -> list[A.TexturedMesh]:
    """The category's meshes: Debian models (at most ``cfg.max_instances``) or procedural ones."""
    if cfg.procedural:
        return procedural_instances(category, seed=cfg.seed)
    if category == "car" and tuple(cfg.car_models) != DEFAULT_CAR_MODELS:
        specs = list_car_models(parse_car_models(cfg.car_models), cache_dir)
    else:
        missing = A.missing_requirements([category])
        if missing:
            raise A.AssetError(
                "the Debian 3D models are not installed: missing "
                + "; ".join(missing)
                + ".\nInstall them with `nvsm data install` (root: apt-get), or pass --procedural for the clearly"
                " labelled parametric fallback (never reported as the benchmark)."
            )
        specs = A.list_instances(category)
    if len(specs) > cfg.max_instances:
        rng = _rng(cfg.seed, "instances", category)
        keep = sorted(rng.choice(len(specs), cfg.max_instances, replace=False).tolist())
        specs = [specs[i] for i in keep]
    return A.load_category(category, cache_dir, specs=specs)


def split_instances(names: Sequence[str], cfg: SynthConfig, category: str) -> tuple[list[int], list[int]]:
    """Indices of train and test instances: a seeded choice per model source (at least 3 test, 3
    train; see :func:`nvsm.data.car_models.split_by_source`). With ``n_train == 0`` (renders of
    unseen car models) every instance is a test instance."""
    n = len(names)
    if cfg.n_train == 0:
        return [], list(range(n))
    if n < 6:
        raise ValueError(f"{category}: need at least 6 instances to split by instance, got {n}")
    train, test = split_by_source(
        names, cfg.test_instance_fraction, lambda *key: _rng(cfg.seed, "split", category, *key)
    )
    if len(test) < 3 or len(train) < 3:
        raise ValueError(f"{category}: {len(train)} train and {len(test)} test instances; need 3 of each")
    return train, test


def render_cutouts(
    renderer: MeshRenderer, meshes: Sequence[A.TexturedMesh], cfg: SynthConfig, rng: np.random.Generator, n: int = 24
) -> list[np.ndarray]:
    """Premultiplied RGBA renders of vehicles (tightly cropped), used as occluders."""
    out = []
    h, w = renderer.size
    for _ in range(n):
        m = meshes[int(rng.integers(len(meshes)))]
        pose = sample_pose(cfg, rng)
        rgba = renderer.render(m, pose, CANONICAL_FOCAL * cfg.scale, (w / 2, h / 2), **sample_light(rng))
        ys, xs = np.nonzero(rgba[..., 3] > 0)
        if len(ys):
            out.append(rgba[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1])
    return out


def build_synth(
    out: str | Path,
    cfg: SynthConfig | None = None,
    cache_dir: Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Build the rendered benchmark into ``out`` (atomically); return its path.

    Raises:
        AssetError: the Debian models are missing (the message says how to install them or to
            use the procedural fallback).
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    cfg = cfg or SynthConfig()
    t0 = time.perf_counter()
    out = Path(out)
    for c in cfg.categories:
        if c not in SYNTH_CROPS:
            raise ValueError(f"category: the rendered benchmark has {sorted(SYNTH_CROPS)}, not {c!r}")
    check_sources(cfg.car_models, cfg.categories, cfg.n_train, cache_dir)
    R.check_config(cfg)
    DatasetWriter.check_target(out, overwrite)  # before the backgrounds and meshes are loaded
    backgrounds = load_backgrounds()
    if not backgrounds:
        raise A.AssetError(f"no background photos found; install the Debian packages {BG_PACKAGES} or scikit-image")
    bg_train, bg_test = split_backgrounds(backgrounds)
    meshes = {c: load_instances(c, cfg, cache_dir) for c in cfg.categories}
    shapes = {c: [m.vertices for m in ms] for c, ms in meshes.items()}  # the cuboids: the models as they are
    if cfg.lamps and "car" in meshes:
        meshes["car"] = [add_lamps(m, seed=zlib.crc32(m.spec.name.encode())) for m in meshes["car"]]
    source = "procedural" if cfg.procedural else "synthetic"
    generator: dict[str, Any] = {
        "command": "nvsm data synth",
        "config": dataclasses.asdict(cfg),
        "asset_packages": {}
        if cfg.procedural
        else debian_package_versions(
            sorted(
                {p for c in cfg.categories for p in A.APT_PACKAGES[c]}
                | set(A.APT_PACKAGES["converter"])
                | set(BG_PACKAGES)
                | set(debian_car_packages(cfg.car_models) if "car" in cfg.categories else ())
            )
        ),
        "backgrounds": {"train": [b.name for b in bg_train], "test": [b.name for b in bg_test]},
        "instances": {},
        "models": {},
        "cuboid_ranges": {},
        "camera": {
            "focal": CANONICAL_FOCAL * cfg.scale,
            "distance": CANONICAL_DISTANCE,
            "crop": {c: list(cfg.crop(c)) for c in cfg.categories},
        },
    }
    if cfg.procedural:
        generator["warning"] = "PROCEDURAL FALLBACK: parametric vehicles, not the rendered benchmark"
    total = sum(cfg.n_train + cfg.n_test for _ in cfg.categories)
    with DatasetWriter(
        out, source=source, generator=generator, overwrite=overwrite, image_format=cfg.image_format
    ) as writer:
        bar = tqdm(total=total, desc="nvsm data synth", unit="img", disable=not progress)
        for cat in cfg.categories:
            ms = meshes[cat]
            names = [m.spec.name for m in ms]
            tr_idx, te_idx = split_instances(names, cfg, cat)
            generator["instances"][cat] = {"train": [names[i] for i in tr_idx], "test": [names[i] for i in te_idx]}
            generator["models"][cat] = model_card(ms)
            shown = R.stretched_point_sets(shapes[cat], cfg.stretch_max, _rng(cfg.seed, "stretch-ranges", cat))
            generator["cuboid_ranges"][cat] = [list(r) for r in cuboid_dimensions_from_points(shown)]
            size = cfg.crop(cat)
            street = R.StreetBackgrounds(cfg.background_dir, size, cfg.seed) if cfg.background_dir else None
            if street is not None:
                generator["street_backgrounds"] = {s: [p.name for p in ps] for s, ps in street.splits.items()}
            h, w = size
            renderer = MeshRenderer(size, cfg.supersample)
            focal = CANONICAL_FOCAL * cfg.scale
            others = [m for c2 in cfg.categories for m in meshes[c2]]
            cutouts = render_cutouts(renderer, others, cfg, _rng(cfg.seed, "cutouts", cat))
            for split, n, idxs, bgs in (
                ("train", cfg.n_train, tr_idx, bg_train),
                ("test", cfg.n_test, te_idx, bg_test),
            ):
                for i in range(n):
                    rng = _rng(cfg.seed, cat, split, i)
                    inst = idxs[int(rng.integers(len(idxs)))]
                    mesh = ms[inst]
                    pose = sample_pose(cfg, rng)
                    pr = (
                        w / 2 + rng.uniform(-1, 1) * cfg.principal_jitter * w,
                        h / 2 + rng.uniform(-1, 1) * cfg.principal_jitter * h,
                    )
                    light = sample_light(rng)
                    draw = R.draw_image(cfg, mesh.texture, pose, light, partial(_rng, cfg.seed, cat, split, i))
                    pose, light = draw.pose, draw.light
                    rgba = renderer.render(mesh, pose, focal, pr, **light, **draw.render)
                    bg = random_crop(bgs[int(rng.integers(len(bgs)))], size, rng)
                    brng = _rng(cfg.seed, cat, split, i, "background")
                    if street is not None and brng.random() < cfg.background_share:
                        bg = street.crop(split, brng)
                    prng = _rng(cfg.seed, cat, split, i, "photometric")  # own stream: the defaults stay as they were
                    img = composite(jitter_body_colour(rgba, cfg.body_colour_jitter, prng), bg)
                    mask = rgba[..., 3] >= 128
                    if mask.sum() < 16:
                        raise RuntimeError(f"{cat}/{split}/{i}: the object is not visible (pose {pose.tolist()})")
                    ys, xs = np.nonzero(mask)
                    bbox = [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
                    levels = cfg.occlusion_levels if split == "test" else (0,)
                    for level in levels:
                        if level == 0:
                            im, frac = img, 0.0
                        else:
                            im, frac, _ = occlude(
                                img, mask, level, rng, cutouts, bg_test if split == "test" else bg_train
                            )
                        if cfg.blur_max > 0 or cfg.noise_max > 0 or cfg.jpeg_quality_min is not None:
                            im = degrade(im, cfg, _rng(cfg.seed, cat, split, i, level, "degrade"))
                        rid = f"{i:05d}" if split == "train" else f"{i:05d}_L{level}"
                        rec = Annotation(
                            id=rid,
                            image="",
                            category=cat,
                            azimuth=float(pose[0]),
                            elevation=float(pose[1]),
                            theta=float(pose[2]),
                            distance=float(pose[3]),
                            focal=focal,
                            principal=[float(pr[0]), float(pr[1])],
                            bbox=bbox,
                            height=h,
                            width=w,
                            instance=names[inst],
                            source=source,
                            occlusion_level=int(level),
                            occlusion=float(frac),
                            extra={"light": light, "base_image": f"{i:05d}", **draw.extra},
                        )
                        writer.add(
                            rec, Image.fromarray(im), split=split, mask=Image.fromarray((mask * 255).astype(np.uint8))
                        )
                    bar.update(1)
            renderer.ctx.release()
        bar.close()
        generator["build_seconds"] = round(time.perf_counter() - t0, 1)
    return out
