"""``nvsm demo``'s settings (:class:`DemoSettings`) and where the demos find their rendered data
(torch-free, as every module of :mod:`nvsm.configs`, so that ``nvsm demo --help`` says it without torch).

:class:`DemoSettings` is the one source of the demo's run settings: ``nvsm demo``'s options are made
from its fields (:func:`nvsm.settings.add_override_arguments`: their help texts, defaults and ranges),
:func:`nvsm.demo.run_demo`, :func:`nvsm.demo_real.run_demo_real` and :func:`nvsm.demo.demo_command` take
their defaults from it, and :meth:`DemoSettings.command` writes the command line of the reports.

Each demo profile other than ``default`` builds a small set of its own, so each has its own folder:
``nvsm demo --quick`` (160 + 40 images per occlusion level) and ``nvsm demo --real --quick`` (48 + 8)
build different sets and never reuse each other's. Both ``default`` profiles use the whole rendered
benchmark (:class:`nvsm.data.synth.SynthConfig`'s defaults, what ``nvsm data synth`` builds), the same
data, in :data:`nvsm.configs.synth.RENDERED_DATA` (:func:`demo_data`, :func:`demo_synth_config`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from nvsm.configs.synth import RENDERED_DATA, SynthConfig
from nvsm.settings import setting, validate

__all__ = ["DEMO_OPTIONS", "DEMO_OUT", "DemoSettings", "RENDERED_DATA", "demo_data", "demo_synth_config"]

DEMO_OUT = {False: "runs/demo", True: "runs/demo-real"}
"""The demos' default output folders: ``nvsm demo`` (``False``) and ``nvsm demo --real`` (``True``)."""


def demo_data(profile: str, real: bool = False) -> str:
    """The rendered dataset of the demo profile ``profile`` (``real``: of ``nvsm demo --real``):
    :data:`RENDERED_DATA` for ``default``, else ``data/synth-<profile>`` (``nvsm demo``) or
    ``data/synth-real-<profile>`` (``nvsm demo --real``)."""
    if profile == "default":
        return RENDERED_DATA
    return f"data/synth-{'real-' if real else ''}{profile}"


def demo_synth_config(profile: str, category: str, n_train: int, n_test: int) -> SynthConfig:
    """What a demo builds in :func:`demo_data`'s folder of the profile ``profile`` when it finds no
    dataset there: for ``default``, the whole rendered benchmark (:class:`SynthConfig`'s defaults, as
    ``nvsm data synth``: that folder is :data:`RENDERED_DATA`); for any other profile (``quick``, a
    test's), a small set of ``category`` alone with the profile's ``n_train`` and ``n_test`` images."""
    if profile == "default":
        return SynthConfig()
    return SynthConfig(categories=(category,), n_train=n_train, n_test=n_test)


@dataclass(frozen=True)
class DemoSettings:
    """The settings of one demo run (``nvsm demo``, ``nvsm demo --real``), validated when built
    (:func:`nvsm.settings.validate`). ``None`` for ``out``, ``data`` and ``real_pool`` means the
    default that depends on the others (:attr:`out_dir`, :meth:`data_dir`; the real photos:
    :func:`nvsm.demo_real.default_pool`)."""

    out: str | None = setting(None, f"output folder (default {DEMO_OUT[False]}, or {DEMO_OUT[True]} with --real)")
    real: bool = setting(
        False, "the real-photo demo: models from rendered labels (and real unlabelled photos) on real photos"
    )
    real_pool: str | None = setting(
        None,
        "with --real: photos with an index.jsonl or a converted dataset (default: "
        "$NVSM_SHARED/data/real_car_photos; with neither, the command stops and says so)",
        metavar="DIR",
    )
    data: str | None = setting(
        None,
        f"dataset (default: {demo_data('default')}; with --quick {demo_data('quick')}, with --real --quick "
        f"{demo_data('quick', real=True)}: each a small set of its own; built if missing)",
    )
    quick: bool = setting(False, "a smoke run of a few minutes (small data, short training)")
    shots: int = setting(7, "labelled images NeMo and NVSM train from (default: {default})", low=1)
    seed: int = setting(0, "seed of the few-shot split, the models and the analyses (default: {default})")
    device: str = setting(
        "cpu",
        "where the models train and are evaluated (cpu, cuda, ...; not with --real, which runs on the CPU; "
        "default: {default})",
    )
    category: str = setting("car", "the category of the rendered-car demo (from Python only)", cli=False)

    def __post_init__(self) -> None:
        validate(self)  # every field's type and range, naming the field

    @classmethod
    def given(cls, **values: Any) -> DemoSettings:
        """The settings with ``values`` over the defaults, where those that are ``None`` are not given
        (the keyword defaults of :func:`nvsm.demo.run_demo` and :func:`nvsm.demo_real.run_demo_real`);
        paths become strings."""
        kw = {k: str(v) if isinstance(v, Path) else v for k, v in values.items() if v is not None}
        return cls(**kw)

    @property
    def profile(self) -> str:
        """The profile the command line picks: ``quick`` with ``--quick``, else ``default``."""
        return "quick" if self.quick else "default"

    @property
    def out_dir(self) -> Path:
        """The output folder: ``out``, else :data:`DEMO_OUT` of the demo."""
        return Path(self.out if self.out is not None else DEMO_OUT[self.real])

    def data_dir(self, profile: str | None = None) -> Path:
        """The rendered dataset: ``data``, else :func:`demo_data` of ``profile`` (default: :attr:`profile`)."""
        return Path(self.data if self.data is not None else demo_data(profile or self.profile, real=self.real))

    def command(self, profile: str | None = None) -> str:
        """The ``nvsm demo`` command line of these settings, each option only where it is not the
        default (the default settings: ``nvsm demo``) and the demo uses it (``--real`` uses neither
        ``shots`` nor ``device``); what only Python can pass (another category, a ``profile`` in place
        of the one ``--quick`` picks: its name) is named after it."""
        cmd = "nvsm demo" + (" --real" if self.real else "") + (" --quick" if self.quick else "")
        if self.real_pool is not None:
            cmd += f" --real-pool {self.real_pool}"
        if self.out_dir != Path(DEMO_OUT[self.real]):
            cmd += f" --out {self.out}"
        if self.data_dir(profile) != Path(demo_data(profile or self.profile, real=self.real)):
            cmd += f" --data {self.data}"
        default = DemoSettings()
        for name in ("seed",) if self.real else ("shots", "seed", "device"):  # the real demo's: seed only
            if getattr(self, name) != getattr(default, name):
                cmd += f" --{name} {getattr(self, name)}"
        python_only = [f"category {self.category!r}"] if self.category != default.category else []
        if profile is not None:
            python_only.append(f"profile {profile!r}")
        return cmd + (f" ({', '.join(python_only)} from Python)" if python_only else "")


DEMO_OPTIONS = tuple(f.name for f in fields(DemoSettings) if f.metadata.get("cli", True))
"""The :class:`DemoSettings` fields ``nvsm demo`` has an option for, in this order (its flags: ``--<name
with dashes>``); ``--no-progress`` aside."""
