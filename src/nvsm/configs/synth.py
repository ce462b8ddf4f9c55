"""The rendered benchmark's settings (:class:`SynthConfig`; torch-free, as every module of
:mod:`nvsm.configs`): typed settings (:func:`nvsm.settings.setting`), validated when built, whose
help texts and defaults ``nvsm data synth`` turns into its options
(:func:`nvsm.settings.add_override_arguments`).

:class:`SynthConfig` is also importable as :class:`nvsm.data.synth.SynthConfig`, where the
benchmark is rendered; the ranges of the realism options are checked there too
(:func:`nvsm.data.realism.check_config`, which also sees that ``background_dir`` is a folder).
"""

from __future__ import annotations

from dataclasses import dataclass

from nvsm.settings import setting, validate

__all__ = [
    "CATEGORIES",
    "DEFAULT_CAR_MODELS",
    "ELEVATION_DISTS",
    "LIGHTINGS",
    "RENDERED_DATA",
    "SYNTH_CROPS",
    "SynthConfig",
]

RENDERED_DATA = "data/synth"
"""Where the whole rendered benchmark is built unless told otherwise (``nvsm data synth --out``), and
read from (``nvsm bench``'s profiles, both demos' ``default`` profiles)."""

SYNTH_CROPS: dict[str, tuple[int, int]] = {"car": (256, 672), "aeroplane": (384, 672), "boat": (320, 672)}
"""Crop ``(H, W)`` per rendered category at scale 1 (NeMo's car crop; the others fit these models)."""
CATEGORIES = tuple(SYNTH_CROPS)
"""The categories the benchmark renders."""
DEFAULT_CAR_MODELS: tuple[str, ...] = ("torcs",)
"""The car-model sources of the benchmark (:mod:`nvsm.data.car_models`)."""
LIGHTINGS = ("default", "wide")
"""Light direction and strength ranges (:attr:`SynthConfig.lighting`)."""
ELEVATION_DISTS = ("normal", "street")
"""Camera elevation distributions (:attr:`SynthConfig.elevation_dist`)."""


@dataclass
class SynthConfig:
    """Settings of the rendered benchmark (every field is recorded in the manifest), validated when
    built (:func:`nvsm.settings.validate`: a wrong type, range or choice raises naming the field).
    Sections: ``data`` (what is rendered), ``realism`` (options toward real photographs; every
    default: off, the benchmark as it was) and ``render`` (fixed by the benchmark: no option)."""

    categories: tuple[str, ...] = setting(
        CATEGORIES, "categories to render (default: all)", section="data", metavar="{" + ",".join(CATEGORIES) + "}"
    )
    """The categories to render (:data:`CATEGORIES`; another name is refused by
    :func:`nvsm.data.synth.build_synth` before any work)."""
    n_train: int = setting(600, "training images per category", section="data", low=0, flag="--train")
    """Training images per category (the unlabelled pool from which labelled subsets are drawn)."""
    n_test: int = setting(
        200, "test images per category (each at every occlusion level)", section="data", low=0, flag="--test"
    )
    """Test images per category, each at every occlusion level."""
    scale: float = setting(
        0.5, "crop scale (1 = NeMo's crops, focal 3000; default {default})", section="data", low=0, low_open=True
    )
    """Crop scale: 1 gives NeMo's crops (car 256x672, focal 3000); 0.5 halves both, for CPU work."""
    seed: int = setting(0, "the data seed (default {default})", section="data")
    occlusion_levels: tuple[int, ...] = setting((0, 1, 2, 3), section="render", low=0, high=3)
    test_instance_fraction: float = setting(0.25, section="render", low=0, high=1)
    max_instances: int = setting(
        48, "at most this many instances per category (default {default})", section="data", low=1
    )
    """At most this many instances per category (a seeded choice), to bound build time."""
    elevation_mean_deg: float = setting(12.0, section="realism")
    elevation_std_deg: float = setting(12.0, section="realism", low=0)
    elevation_range_deg: tuple[float, float] = setting(
        (-15.0, 60.0),
        "elevations are clipped to this range, degrees (default {default}; street photos: e.g. 0 15)",
        section="realism",
        flag="--elevation-range",
        metavar=("LO", "HI"),
    )
    theta_std_deg: float = setting(5.0, section="render", low=0)
    theta_max_deg: float = setting(15.0, section="render", low=0)
    distance_jitter: float = setting(0.1, section="render", low=0)
    """Distance uniform in ``5 * [1 - j, 1 + j]``."""
    principal_jitter: float = setting(0.03, section="render", low=0)
    """Principal point offset uniform in ``+-j * (W, H)`` around the crop centre."""
    supersample: int = setting(2, section="render", low=1)
    procedural: bool = setting(
        False, "parametric vehicles instead of the Debian models (fallback; never the benchmark)", section="data"
    )
    """Use parametric vehicles instead of the Debian models (a fallback, never the benchmark)."""
    image_format: str = setting("jpg", section="render")
    body_colour_jitter: float = setting(
        0.0, "body hue/saturation randomisation, 0-0.5 (0: off)", section="realism", low=0, flag="--colour-jitter"
    )
    """Photometric realism options (ours; 0 = off, the benchmark as before): rotate the hue of the
    rendered vehicle by up to this fraction of the colour circle (uniform in ``[-j, j]``) and scale
    its saturation by ``U(1 - j, 1 + j)``, so body colours are not only the models' own liveries."""
    blur_max: float = setting(
        0.0, "Gaussian blur sigma up to this many pixels (0: off)", section="realism", low=0, flag="--blur"
    )
    """Gaussian blur of the whole image with sigma ``U(0, blur_max)`` pixels (defocus, motion)."""
    noise_max: float = setting(
        0.0, "sensor noise std up to this, 0-255 units (0: off)", section="realism", low=0, flag="--noise"
    )
    """Gaussian sensor noise with a standard deviation ``U(0, noise_max)`` (in 0-255 units)."""
    jpeg_quality_min: int | None = setting(
        None, "re-encode as JPEG at quality between this and 95", section="realism", flag="--jpeg-quality"
    )
    """Re-encode each image as JPEG at a quality ``U(jpeg_quality_min, 95)`` before it is stored."""
    lamps: bool = setting(False, "cars: red tail lamps and pale head lamps on every model", section="realism")
    """Cars only: red tail lamps and pale head lamps on every car model (:mod:`nvsm.data.lamps`),
    the front/back cue of real cars that the models' liveries often lack."""
    car_models: tuple[str, ...] = setting(DEFAULT_CAR_MODELS, section="realism")
    """Cars only: the car-model sources (:mod:`nvsm.data.car_models`): ``torcs`` (the benchmark),
    ``metadrive``, ``smarts``, ``folder:PATH`` (Kenney and OpenMATERIAL), ``trigger-rally`` (the
    renders of unseen car models, never for training)."""
    # Renders that transfer (:mod:`nvsm.data.realism`; every default: off, the benchmark as it was).
    body_paint: float = setting(0.0, "share of images repainted in a real car colour", section="realism")
    """Share of images whose body is repainted in a real car paint colour (lamps, glass kept)."""
    body_hsv_jitter: float = setting(0.0, "else the livery's hue/sat/value jitter, 0-1", section="realism")
    """Else the body's own livery: hue ``U(-j, j)`` of the circle, saturation and value scaled."""
    body_pattern: float = setting(0.0, "share of images with a random body pattern", section="realism")
    """Share of images whose body gets a random two-colour procedural pattern."""
    specular_max: float = setting(
        0.0, "metallic-like highlight strength up to this (0: off)", section="realism", flag="--specular"
    )
    """Metallic-like highlight strength ``U(0, specular_max)`` (0: matte, as before)."""
    lighting: str = setting("default", "light direction/strength range", section="realism", choices=LIGHTINGS)
    """``default`` (:func:`nvsm.data.synth.sample_light`) or ``wide`` (:func:`nvsm.data.realism.sample_wide_light`)."""
    background_dir: str | None = setting(
        None, "street photos (or KITTI image_2 + label_2) as backgrounds", section="realism"
    )
    """A folder of street photos (or KITTI-style ``image_2/`` + ``label_2/``: crops avoid the boxes)."""
    background_share: float = setting(1.0, "share of images on --background-dir photos", section="realism")
    """With ``background_dir``: the share of images on its photos (the rest: the default photos)."""
    elevation_dist: str = setting("normal", "street: 80% in 0-20 deg", section="realism", choices=ELEVATION_DISTS)
    """``normal`` (the ``elevation_*`` fields) or ``street`` (80% in 0-20 degrees, 20% in 20-40)."""
    stretch_max: float = setting(
        0.0, "per-axis model stretch U(1-s, 1+s) (e.g. 0.1)", section="realism", flag="--stretch"
    )
    """Per-image stretch of the model's width, length and height, each ``U(1 - s, 1 + s)``."""

    def __post_init__(self) -> None:
        validate(self)  # every field's type, range and choices, naming the field (nvsm.settings)

    def crop(self, category: str) -> tuple[int, int]:
        """The crop ``(H, W)`` of ``category`` at :attr:`scale` (multiples of 8)."""
        h, w = SYNTH_CROPS[category]
        return (max(8, int(round(h * self.scale / 8)) * 8), max(8, int(round(w * self.scale / 8)) * 8))
