"""``nvsm data install``: the Debian packages of the rendered benchmark (3D models, converter,
backgrounds, Trigger Rally's cars for the renders of unseen car models) and the vehicle folders of
the MetaDrive and SMARTS wheels (:func:`nvsm.data.car_models.install_car_models`)."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

from nvsm.data import assets as A
from nvsm.data.backgrounds import APT_PACKAGES as BG_PACKAGES
from nvsm.data.car_models import TRIGGER_APT, install_car_models

log = logging.getLogger(__name__)


def install_command(categories: Sequence[str] = ("car", "aeroplane", "boat")) -> list[str]:
    """The ``apt-get install`` command line for the models, converter and backgrounds (and, with
    cars, ``trigger-rally-data``: the renders of unseen car models)."""
    pk = list(A.APT_PACKAGES["converter"]) + [p for c in categories for p in A.APT_PACKAGES[c]] + list(BG_PACKAGES)
    if "car" in categories:
        pk.append(TRIGGER_APT)
    return ["apt-get", "install", "-y", "--no-install-recommends", *dict.fromkeys(pk)]


def install_assets(
    categories: Sequence[str] = ("car", "aeroplane", "boat"),
    *,
    car_models: bool = True,
    wheels: Path | str | None = None,
    cache_dir: Path | str | None = None,
) -> int:
    """Install the Debian packages (needs root and apt-get), then, with cars and ``car_models``,
    the MetaDrive and SMARTS vehicle folders (``wheels``: a folder holding the two wheels, for a
    machine without network); returns 0, else the exit code of a failing step."""
    status = _install_debian(categories)
    if car_models and "car" in categories:  # needs no root: tried even when apt-get could not run
        status = install_car_models(cache_dir, wheels) or status
    return status


def _install_debian(categories: Sequence[str]) -> int:
    if shutil.which("apt-get") is None:
        log.error(
            "apt-get not found: this is not a Debian-like system. Use `nvsm data synth --procedural` for the "
            "parametric fallback."
        )
        return 2
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        log.error(
            "installing Debian packages needs root; run as root or: sudo %s", " ".join(install_command(categories))
        )
        return 2
    r = subprocess.run(["apt-get", "update"], check=False)
    if r.returncode != 0:
        return r.returncode
    return subprocess.run(install_command(categories), check=False).returncode
