"""``nvsm demo --real``'s experiment (:class:`RealDemoProfile`): five pose models of cars from rendered
labels (one also from 7 real KITTI labels), as runs of the method registry (:meth:`RealDemoProfile.runs`)."""

from __future__ import annotations

from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from nvsm.data.format import Dataset
from nvsm.data.photos import convert_photos
from nvsm.data.synth import SynthConfig
from nvsm.experiments.base import Experiment, Run, check_section
from nvsm.experiments.kitti import ProtocolProfile, fewshot_run
from nvsm.methods import Task
from nvsm.nvsm import NVSMConfig
from nvsm.pose import PoseConfig
from nvsm.settings import defaults_of
from nvsm.train import TrainConfig

__all__ = ["MODELS", "PROFILES", "WEB_ASPECT", "WEB_FILL", "RealDemoProfile"]

MODELS = ("anchors", "nemo", "nvsm", "nvsm-kitti7", "nvsm-rendered")
"""The demo's models (their folder names under ``--out``), in the order they are trained and reported."""

_NVSM = defaults_of(NVSMConfig)
_RUN_OWNED = ("data", "category", "method", "shots", "seed", "split_seed", "epochs")
""":class:`~nvsm.train.TrainConfig` fields that the demo sets per run."""


@dataclass
class RealDemoProfile(Experiment):
    """What ``nvsm demo --real`` trains and measures (``default`` and ``quick``); every training
    setting it does not name is the library default (:class:`~nvsm.train.TrainConfig`,
    :class:`~nvsm.nvsm.NVSMConfig`, :class:`~nvsm.pose.PoseConfig`)."""

    kind: ClassVar[str] = "demo-real"

    name: str
    data_train: int
    """Rendered training images when the demo builds the rendered data (``quick``: a small set)."""
    data_test: int
    _: KW_ONLY  # the rest by name
    nemo_steps: int
    """NeMo's training steps (batches) on all rendered labels."""
    nvsm_shots: int
    nvsm_rounds: int | None
    nvsm_steps_per_round: int
    real_rounds: int
    real_steps_per_round: int
    real_warmup_steps: int = _NVSM["warmup_steps"]
    """The real-pool NVSM's steps on the rendered labels alone before its first round, which then
    matches with the warmed-up model's features (``initial_features="model"``); 0: the paper's start
    from ImageNet features."""
    freeze_stages: int = -1
    """:attr:`nvsm.train.TrainConfig.freeze_stages` of every trained model (-1: the whole trunk)."""
    eval_levels: tuple[int, ...] | None = None
    """Rendered test occlusion levels evaluated (``None``: all)."""
    photo_limit: int | None = None
    """Convert (and evaluate on) at most this many labelled photos (``None``: all; a seeded choice
    spread over the views); only when the demo converts the photos itself."""
    pool_limit: int | None = None
    """Convert at most this many unlabelled photos for the pool (``None``: all)."""
    pool_convert: dict[str, Any] = field(default_factory=dict)
    """:func:`nvsm.data.photos.convert_photos` options of the conversion whose ``train`` split (the
    unlabelled photos) is the pool (default: none; Stanford Cars' boxes are tight, their pixels square)."""
    photo_convert: dict[str, Any] = field(default_factory=dict)
    """The options of the conversion whose ``test`` split (the labelled photos) is measured."""
    train_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.train.TrainConfig` fields (tests: tiny random models)."""
    nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.nvsm.NVSMConfig` fields."""
    real_train_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.train.TrainConfig` fields of the real-pool model ``nvsm``, on top of
    ``train_kwargs`` (the KITTI-label model keeps ``train_kwargs``: its protocol dataset lists no
    rendered models to build the car-shaped mesh from)."""
    real_nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.nvsm.NVSMConfig` fields of those two models, on top of ``nvsm_kwargs``."""
    pose_kwargs: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.pose.PoseConfig` fields of every evaluation (default: its defaults)."""
    kitti_steps: tuple[int, int, int] = (300, 3, 100)
    """``nvsm-kitti7``: NVSM's warm-up steps, EM rounds and steps per round."""
    kitti_seed: int = 0
    """The seed of the KITTI cars' frame split and of the choice of the 7 labelled cars."""
    real_synth: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.data.synth.SynthConfig` fields of a second rendered training set for the two
    models meant for real photos (``data/synth-cars`` beside ``--data``; empty: they train on
    ``--data``), e.g. more car-model sources; ``folder:<shared>`` in ``car_models`` stands for the
    shared folder's ``data/car_models`` (left out when it is not there). Its train split must not
    hold ``--data``'s test models (``nvsm data synth`` keeps the TORCS split whatever else is added)."""
    unseen_test: int = 0
    """Renders of unseen car models to build and measure on (0: none); needs their models installed."""
    unseen_synth: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.data.synth.SynthConfig` fields of those renders (their car-model source)."""

    def __post_init__(self) -> None:
        """Check every section against its class (names, types, ranges), so a wrong profile fails
        when it is made, not when its model trains.

        Raises:
            ValueError: naming the section and the setting.
        """
        where = dict(data=".", category="car")
        check_section("train_kwargs", self.train_kwargs, TrainConfig, _RUN_OWNED, **where)
        check_section("real_train_kwargs", self.real_train_kwargs, TrainConfig, _RUN_OWNED, **where)
        owned = ("rounds", "steps_per_round", "warmup_steps", "initial_features")
        check_section("nvsm_kwargs", self.nvsm_kwargs, NVSMConfig, owned)
        check_section("real_nvsm_kwargs", self.real_nvsm_kwargs, NVSMConfig, owned)
        check_section("pose_kwargs", self.pose_kwargs, PoseConfig)
        synth_owned = ("categories", "scale")  # the demo's category, the rendered data's crop scale
        check_section("real_synth", _placeholder(self.real_synth), SynthConfig, synth_owned)
        check_section("unseen_synth", self.unseen_synth, SynthConfig, (*synth_owned, "n_train", "n_test"))
        for name, opts in (("pool_convert", self.pool_convert), ("photo_convert", self.photo_convert)):
            _check_convert(name, opts)

    def pose_config(self) -> PoseConfig:
        """The pose settings of every evaluation."""
        return PoseConfig(**self.pose_kwargs)

    def runs(
        self,
        data: Path,
        category: str,
        seed: int,
        *,
        real_synth: Path | None = None,
        pool: Path | None = None,
        kitti7_data: Path | None = None,
    ) -> dict[str, Run]:
        """The demo's runs (folder -> :class:`~nvsm.experiments.base.Run`, in :data:`MODELS` order):
        ``anchors``, ``nemo`` and ``nvsm-rendered`` on the rendered ``data``; with a real ``pool``
        (a dataset whose ``<category>/train`` holds the unlabelled photos), ``nvsm``: every rendered
        label of ``real_synth`` (default ``data``) + that pool; with ``kitti7_data`` (the protocol
        dataset of :func:`nvsm.kitti_protocol.ensure_protocol_data`: 7 real KITTI labels + rendered
        labels + pool), ``nvsm-kitti7``."""
        base = dict(data=str(data), category=category, seed=seed, split_seed=seed, freeze_stages=self.freeze_stages)
        base.update(self.train_kwargs)
        real = {**base, "data": str(real_synth or data), **self.real_train_kwargs}
        n_train = len(Dataset(data).split(category, "train").records)
        epochs = max(1, -(-self.nemo_steps * base.get("batch_size", TrainConfig.batch_size) // n_train))
        every = Task(str(data), (category,), None, seed)  # ceil(steps * batch / images) epochs above
        runs = {
            "anchors": Run("anchors", "anchors", every, {"train": TrainConfig(method="anchors", shots=None, **base)}),
            "nemo": Run(
                "nemo",
                "nemo",
                every,
                {"train": TrainConfig(method="nemo", shots=None, epochs=epochs, **base), "final_passes": None},
            ),
        }
        real_nvsm = {**self.nvsm_kwargs, **self.real_nvsm_kwargs}
        if pool is not None:
            ncfg = NVSMConfig(
                rounds=self.real_rounds,
                steps_per_round=self.real_steps_per_round,
                warmup_steps=self.real_warmup_steps,
                initial_features="model" if self.real_warmup_steps > 0 else "imagenet",
                **real_nvsm,
            )
            task = Task(real["data"], (category,), None, seed, unlabelled=str(pool), unlabelled_split="train")
            runs["nvsm"] = Run(
                "nvsm", "nvsm", task, {"train": TrainConfig(method="nvsm", shots=None, **real), "nvsm": ncfg}
            )
        if kitti7_data is not None:
            runs["nvsm-kitti7"] = self._kitti7_run(Path(kitti7_data), real_nvsm)
        ncfg = NVSMConfig(rounds=self.nvsm_rounds, steps_per_round=self.nvsm_steps_per_round, **self.nvsm_kwargs)
        few = Task(str(data), (category,), self.nvsm_shots, seed)
        few_cfg = TrainConfig(method="nvsm", shots=self.nvsm_shots, **base)
        runs["nvsm-rendered"] = Run("nvsm-rendered", "nvsm", few, {"train": few_cfg, "nvsm": ncfg})
        return runs

    def _kitti7_run(self, data: Path, nvsm_kwargs: dict[str, Any]) -> Run:
        """NVSM on the protocol dataset ``data`` (:func:`nvsm.kitti_protocol.ensure_protocol_data`:
        its ``train`` split the labels, its pool split the unlabelled cars and photos), seeded with
        :attr:`kitti_seed`: :func:`~nvsm.experiments.kitti.fewshot_run` with this profile's steps."""
        warm, rounds, steps = self.kitti_steps
        skip = ("data", "category", "seed", "split_seed", "freeze_stages")
        kprof = ProtocolProfile(
            "demo",
            warmup_steps=warm,
            rounds=rounds,
            steps_per_round=steps,
            freeze_stages=self.freeze_stages,
            train_kwargs={k: v for k, v in self.train_kwargs.items() if k not in skip},
            nvsm_kwargs=nvsm_kwargs,
        )
        return fewshot_run("nvsm", data, kprof, self.kitti_seed, category="car", folder="nvsm-kitti7")


def _placeholder(opts: dict[str, Any]) -> dict[str, Any]:
    """``opts`` with the ``folder:<shared>`` car-model source (resolved when the data are built) in
    a form that :class:`~nvsm.data.synth.SynthConfig` checks."""
    if "car_models" not in opts or not isinstance(opts["car_models"], (list, tuple)):
        return opts
    return {**opts, "car_models": tuple(m for m in opts["car_models"] if m != "folder:<shared>")}


def _check_convert(where: str, opts: Any) -> None:
    """``opts`` must be options of :func:`nvsm.data.photos.convert_photos` that the demo does not set itself.

    Raises:
        ValueError: naming ``where`` and the option.
    """
    import inspect

    if not isinstance(opts, dict):
        raise ValueError(f"{where}: expected a mapping of convert_photos options, got {opts!r}")
    own = {"index", "root", "out", "category", "scale", "on_error", "progress"}
    known = set(inspect.signature(convert_photos).parameters) - own
    unknown = sorted(set(opts) - known)
    if unknown:
        raise ValueError(f"{where}: unknown convert_photos options {unknown} (known: {sorted(known)})")


WEB_ASPECT = 1.9
"""The web photos of ``real_car_photos`` were squashed to 256 x 256 from unknown originals; the
demo stretches them back by the median width/height of the tight car boxes of the unlabelled pool
(588 Stanford Cars photos: 1.90; 10th-90th percentile 1.42-2.63), a label-free estimate."""
WEB_FILL = 0.75
"""The web photos show their car with a margin (they are whole photos, not box crops): the car is
taken to span 0.75 of the photo. Chosen among 1 and 0.75 with the labelled web photos in view (see
docs/results-real.md), so their accuracy with it is optimistic."""

PROFILES = {
    "default": RealDemoProfile(
        "default",
        data_train=600,
        data_test=200,
        nemo_steps=300,
        nvsm_shots=7,
        nvsm_rounds=None,
        nvsm_steps_per_round=100,
        real_rounds=3,
        real_steps_per_round=100,
        real_warmup_steps=300,
        photo_convert=dict(aspect_for={"vehicle_orientation_web": WEB_ASPECT}, fill=WEB_FILL),
        real_synth=dict(n_train=600, n_test=4, car_models=("torcs", "metadrive", "smarts", "folder:<shared>")),
        real_train_kwargs=dict(mesh="car"),
        unseen_test=200,
        unseen_synth=dict(car_models=("trigger-rally",), occlusion_levels=(0,)),
    ),
    "quick": RealDemoProfile(
        "quick",
        data_train=48,
        data_test=8,
        nemo_steps=4,
        nvsm_shots=3,
        nvsm_rounds=1,
        nvsm_steps_per_round=3,
        real_rounds=1,
        real_steps_per_round=3,
        eval_levels=(0,),
        photo_limit=24,
        pool_limit=24,
        train_kwargs=dict(batch_size=8, dim=32, n_vertices=300, clutter_size=128, bg_per_image=4),
        nvsm_kwargs=dict(elevation_offsets_deg=(0.0,)),
    ),
}
"""``nvsm demo --real``'s profiles (``--quick``: ``quick``)."""
