"""A whole training run's configuration, read from YAML and written resolved, and named presets.

:class:`RunConfig` is the method's name (a registered method, :mod:`nvsm.methods`), the training
settings (:class:`~nvsm.configs.train.TrainConfig`, sections ``data``, ``model``, ``optimisation``; see
:mod:`nvsm.settings`) and the method's own settings (a section named after it, e.g. ``nvsm``:
:class:`~nvsm.configs.nvsm.NVSMConfig`), read from nested YAML (:meth:`RunConfig.load`)::

    method: nvsm
    data: {data: data/synth, category: car, shots: 7}
    optimisation: {batch_size: 16, lr: 0.0003}
    nvsm: {warmup_steps: 300, initial_features: model}

and written resolved (every setting) into the run folder as ``config.yaml`` by ``nvsm train``.
Named presets ship in ``nvsm/configs/presets/`` (:func:`preset_path`): ``recommended`` holds the
settings behind the benchmark's best numbers (the ``default`` profile's NVSM settings).

The module imports no torch (the method registry loads when a run file is read), so ``nvsm --help``
stays fast.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from nvsm.configs.train import TrainConfig
from nvsm.run_file import run_file_sections
from nvsm.settings import merge, read_yaml, section_fields

__all__ = ["PRESET_DIR", "RunConfig", "preset_path"]

PRESET_DIR = Path(__file__).parent / "configs" / "presets"


def preset_path(name: str) -> Path:
    """The YAML file of the shipped preset ``name`` (or ``name`` itself when it is a file).

    Raises:
        ValueError: neither a file nor a shipped preset (the message lists them).
    """
    path = Path(name)
    if path.is_file():
        return path
    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        shipped = sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))
        raise ValueError(f"--preset: {name!r} is neither a file nor a shipped preset ({', '.join(shipped)})")
    return path


@dataclass
class RunConfig:
    """One training run: ``method`` (a registered method's name, :mod:`nvsm.methods`), ``train``
    (:class:`~nvsm.configs.train.TrainConfig`, sections ``data``, ``model``, ``optimisation``), ``options``
    (the method's own settings object, e.g. :class:`~nvsm.nvsm.NVSMConfig`, or ``None``) and
    ``pool`` (NVSM's unlabelled pool: ``{"unlabelled": DATA or None, "unlabelled_split": "train"}``)."""

    method: str
    train: Any
    options: Any = None
    pool: dict[str, Any] = field(default_factory=lambda: {"unlabelled": None, "unlabelled_split": "train"})

    @staticmethod
    def from_dict(d: dict[str, Any], where: str = "config") -> RunConfig:
        """A run configuration from nested sections (what :meth:`to_dict` writes).

        Raises:
            ValueError: unknown method, section or setting, or a setting of the wrong type or range
                (naming ``where`` and the setting).
        """
        from nvsm.methods import get_method  # the registry imports the methods (torch): only when a run is read

        d = dict(d)
        name = d.pop("method", "nemo")
        try:
            method = get_method(name)
        except ValueError as exc:
            raise ValueError(f"{where}: method: {exc}") from None
        opt_cls = method.options_class
        by_section = section_fields(TrainConfig)
        flat: dict[str, Any] = {}
        pool = {"unlabelled": None, "unlabelled_split": "train"}
        known = set(by_section) | {"pool"} | ({method.name} if opt_cls else set())
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{where}: unknown sections {unknown} for method {name!r} (known: {sorted(known)})")
        for sec, fs in by_section.items():
            vals = d.get(sec) or {}
            if not isinstance(vals, dict):
                raise ValueError(f"{where}: {sec}: expected a mapping of settings, got {vals!r}")
            names = {f.name for f in fs}
            bad = sorted(set(vals) - names)
            if bad:
                raise ValueError(f"{where}: {sec}: unknown settings {bad} (known: {sorted(names)})")
            flat.update(vals)
        extra = d.get("pool") or {}
        bad = sorted(set(extra) - set(pool))
        if bad:
            raise ValueError(f"{where}: pool: unknown settings {bad} (known: {sorted(pool)})")
        pool.update(extra)
        for req in ("data", "category"):
            if flat.get(req) is None:
                raise ValueError(f"{where}: data: {req!r} is required (in the file or as --{req})")
        own = (d.get(method.name) or {}) if opt_cls else {}
        if not isinstance(own, dict):
            raise ValueError(f"{where}: {method.name}: expected a mapping of settings, got {own!r}")
        names = {f.name for f in dataclasses.fields(opt_cls)} if opt_cls else set()
        bad = sorted(set(own) - names)
        if bad:
            raise ValueError(f"{where}: {method.name}: unknown settings {bad} (known: {sorted(names)})")
        try:
            train = TrainConfig(method=name, **flat)
            options = opt_cls(**own) if opt_cls else None
        except (TypeError, ValueError) as exc:  # a wrong type or range: the message names the field
            raise ValueError(f"{where}: {exc}") from None
        return RunConfig(name, train, options, pool)

    @staticmethod
    def load(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
        """:meth:`from_dict` of the YAML file ``path`` with ``overrides`` (nested, e.g. from CLI
        flags) merged over it."""
        return RunConfig.from_dict(merge(read_yaml(path), overrides or {}), str(path))

    def to_dict(self) -> dict[str, Any]:
        """Every setting, nested by section (JSON/YAML values)."""
        return run_file_sections(self.train, self.options, self.pool, method=self.method)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)
