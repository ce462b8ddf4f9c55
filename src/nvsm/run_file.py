"""A run file's layout (``config.yaml``, what ``nvsm train --config`` reads): a run's settings nested
by section, written once for :meth:`nvsm.config.RunConfig.to_dict` and for the engine, which writes
a run folder's ``config.yaml`` at its start (:func:`nvsm.engine.write_run_file`). Torch-free, as
:mod:`nvsm.config` (read by ``nvsm train``'s options) must be.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Any

from nvsm.io import json_default, json_text
from nvsm.settings import section_fields

__all__ = ["run_file_sections"]


def run_file_sections(
    cfg: Any, options: Any = None, pool: dict[str, Any] | None = None, method: str | None = None
) -> dict[str, Any]:
    """The run file of a run, as JSON values: ``method`` (default ``cfg.method``), every training
    setting of ``cfg`` (a :class:`~nvsm.configs.train.TrainConfig`) by section, the method's own
    settings (``options``, a dataclass, in a section named after the method) and the unlabelled
    ``pool`` (when it names one)."""
    method = cfg.method if method is None else method
    flat = json.loads(json_text(asdict(cfg), default=json_default))
    out = {
        "method": method,
        **{sec: {f.name: flat[f.name] for f in fs} for sec, fs in section_fields(type(cfg)).items()},
    }
    if options is not None:
        out[method] = json.loads(json_text(asdict(options), default=json_default))
    if pool and pool.get("unlabelled") is not None:
        out["pool"] = json.loads(json_text(dict(pool), default=json_default))
    return out
