"""``nvsm data install`` (nvsm.data.install): the apt-get command line and the refusals before it,
without network or root (``shutil.which``, ``os.geteuid``, ``subprocess.run`` and the car-model
download are replaced by recorders)."""

from __future__ import annotations

import logging
import subprocess

from nvsm.data import assets as A
from nvsm.data import install as I
from nvsm.data.backgrounds import APT_PACKAGES as BG_PACKAGES


def test_install_command_lists_each_package_once_converter_first():
    cmd = I.install_command(["car", "car"])
    assert cmd[:4] == ["apt-get", "install", "-y", "--no-install-recommends"]
    packages = cmd[4:]
    assert len(packages) == len(set(packages))
    assert packages[: len(A.APT_PACKAGES["converter"])] == list(A.APT_PACKAGES["converter"])
    assert set(A.APT_PACKAGES["car"]) | set(BG_PACKAGES) | {"trigger-rally-data"} <= set(packages)
    boat = I.install_command(["boat"])[4:]
    assert set(A.APT_PACKAGES["boat"]) <= set(boat) and "trigger-rally-data" not in boat
    car_only = set(A.APT_PACKAGES["car"]) - set(A.APT_PACKAGES["boat"]) - set(A.APT_PACKAGES["converter"])
    assert car_only and not car_only & set(boat)


class Machine:
    """A stand-in system: which commands exist, whether we are root, the exit code of each apt-get
    step (``update``, ``install``), and everything that was run, in order."""

    def __init__(self, monkeypatch, *, apt: bool = True, root: bool = True, codes: dict | None = None):
        self.ran: list = []
        self.codes = codes or {}
        monkeypatch.setattr(I.shutil, "which", lambda name: f"/usr/bin/{name}" if apt else None)
        monkeypatch.setattr(I.os, "geteuid", lambda: 0 if root else 1000)
        monkeypatch.setattr(I.subprocess, "run", self.run)
        monkeypatch.setattr(I, "install_car_models", self.car_models)

    def run(self, cmd, check=False):
        self.ran.append(cmd[1])
        return subprocess.CompletedProcess(cmd, self.codes.get(cmd[1], 0))

    def car_models(self, cache_dir, wheels):
        self.ran.append(("car_models", cache_dir, wheels))
        return self.codes.get("car_models", 0)


def test_as_root_apt_get_updates_then_installs_then_the_car_models(monkeypatch):
    m = Machine(monkeypatch)
    assert I.install_assets(["car"], wheels="w", cache_dir="c") == 0
    assert m.ran == ["update", "install", ("car_models", "c", "w")]
    m.ran.clear()
    assert I.install_assets(["boat"]) == 0  # no cars: no car models
    assert m.ran == ["update", "install"]
    m.ran.clear()
    assert I.install_assets(["car"], car_models=False) == 0
    assert m.ran == ["update", "install"]


def test_a_failed_apt_get_step_gives_its_exit_code(monkeypatch):
    m = Machine(monkeypatch, codes={"update": 100})
    assert I.install_assets(["boat"]) == 100
    assert m.ran == ["update"]  # nothing installed after a failed update
    m = Machine(monkeypatch, codes={"install": 7})
    assert I.install_assets(["boat"]) == 7
    m = Machine(monkeypatch, codes={"car_models": 2})
    assert I.install_assets(["car"]) == 2  # the car models' failure when apt-get went well


def test_without_root_or_apt_get_nothing_runs_but_the_car_models(monkeypatch, caplog):
    caplog.set_level(logging.ERROR, logger=I.__name__)
    m = Machine(monkeypatch, root=False)
    assert I.install_assets(["car"]) == 2
    assert m.ran == [("car_models", None, None)]  # needs no root: tried anyway
    assert "sudo " + " ".join(I.install_command(["car"])) in caplog.text
    caplog.clear()
    m = Machine(monkeypatch, apt=False)
    assert I.install_assets(["boat"]) == 2 and m.ran == []
    assert "not a Debian-like system" in caplog.text and "--procedural" in caplog.text
