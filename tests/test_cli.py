import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import nvsm
from nvsm.cli import build_parser, main
from nvsm.configs.pose import PoseConfig

SRC = Path(__file__).resolve().parents[1] / "src"


def test_smoke_run_end_to_end(tmp_path, capsys):
    rc = main(["smoke", "--out", str(tmp_path), "--steps", "60", "--skip-data"])
    assert rc == 0
    report = json.loads((tmp_path / "smoke.json").read_text())
    assert report["pose_recovery"]["final_error_deg"] < 2.0
    assert report["pose_recovery"]["initial_error_deg"] > report["pose_recovery"]["final_error_deg"]
    assert (tmp_path / "smoke_views.png").stat().st_size > 1000
    assert len(report["visible_vertices_per_view"]) == 8


def test_info(capsys):
    assert main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    # it reports the interpreter and torch that run it, whichever versions they are (no pin)
    assert info["torch"] == torch.__version__ and info["python"] == platform.python_version()
    assert info["nvsm"] == nvsm.__version__ and info["torch_threads"] == torch.get_num_threads()
    assert info["cuda_available"] == torch.cuda.is_available()
    # exactly one of a renderer name and the reason there is none
    assert (info["gl_renderer"] is None) == (not info["gl_backend"])
    assert (info["gl_error"] is None) == info["gl_backend"]


HEAVY = ("torch", "torchvision", "timm", "numpy", "PIL", "scipy", "matplotlib", "trimesh", "moderngl")
"""Modules ``nvsm --help`` and ``nvsm CMD --help`` must not import (each costs a noticeable share of a second)."""


def test_help_of_every_command_imports_no_heavy_module():
    """`nvsm --help` and `nvsm CMD --help` of every command and subcommand print their help and
    exit 0 without importing torch (or numpy, ...): the parser is built from torch-free modules and
    each command imports what it runs when it runs."""
    code = textwrap.dedent(f"""
        import argparse, contextlib, io, sys
        from nvsm.cli import build_parser, main

        def paths(parser, prefix=()):
            yield prefix
            for action in parser._actions:
                if isinstance(action, argparse._SubParsersAction):
                    for name, sub in action.choices.items():
                        yield from paths(sub, prefix + (name,))

        seen = []
        for path in paths(build_parser()):
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                try:
                    main([*path, "--help"])
                except SystemExit as exc:
                    assert exc.code == 0, (path, exc.code)
            assert out.getvalue().startswith("usage: nvsm"), (path, out.getvalue()[:200])
            seen.append(" ".join(path))
        heavy = sorted(m for m in {HEAVY!r} if m in sys.modules)
        assert not heavy, heavy
        print(len(seen), "|".join(seen))
    """)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    n, commands = res.stdout.split(" ", 1)
    assert {"", "train", "eval", "predict", "data synth", "data split", "analyse pca", "kitti-protocol"} <= set(
        commands.strip().split("|")
    ), commands
    assert int(n) >= 20
    res = subprocess.run(
        [sys.executable, "-m", "nvsm.cli", "--help"], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0 and res.stdout.startswith("usage: nvsm"), res.stderr


def test_eval_and_predict_pose_options_are_pose_configs_settings(capsys):
    """`nvsm eval`'s and `nvsm predict`'s render-and-compare options are generated from PoseConfig:
    its help texts (with its defaults), its ranges; not given, they leave PoseConfig's values."""
    ap = build_parser()
    with pytest.raises(SystemExit):
        ap.parse_args(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    steps = PoseConfig.__dataclass_fields__["steps"]
    assert steps.metadata["help"].format(default=steps.default) in text
    assert f"(default {PoseConfig().starts}, as NeMo)" in text
    args = ap.parse_args(["eval", "--run", "r", "--data", "d"])
    assert (args.steps, args.starts, args.backend, args.flip_test, args.front_back) == (None, None, None, False, False)
    args = ap.parse_args(["eval", "--run", "r", "--data", "d", "--steps", "0", "--front-back-diagonal"])
    assert args.steps == 0 and args.front_back_diagonal and not args.front_back
    for bad, msg in ((["--steps", "-1"], "must be >= 0, got -1"), (["--starts", "x"], "expected a whole number")):
        with pytest.raises(SystemExit):
            ap.parse_args(["eval", "--run", "r", "--data", "d", *bad])
        assert msg in capsys.readouterr().err
    args = ap.parse_args(["predict", "--run", "r", "a.jpg", "--front-back"])
    assert args.front_back and not args.front_back_diagonal


def test_data_synth_options_are_synth_configs_settings(capsys):
    """`nvsm data synth`'s options are generated from SynthConfig (torch-free, nvsm.configs.synth):
    the same flags as before, each setting's help and default the class's; not given, they leave the
    class's defaults; given, each sets its setting, checked as SynthConfig checks it."""
    from nvsm.cli.data import synth_config
    from nvsm.configs.synth import SynthConfig

    ap = build_parser()
    assert synth_config(ap.parse_args(["data", "synth"])) == SynthConfig()
    flags = "--categories car boat --train 3 --test 1 --scale 0.25 --seed 2 --max-instances 5 --procedural "
    flags += "--elevation 7 5 --elevation-range 0 15 --colour-jitter 0.1 --blur 1 --noise 2 --jpeg-quality 80 --lamps "
    flags += "--car-models torcs,smarts --body-paint 0.5 --body-hsv-jitter 0.2 --body-pattern 0.1 --specular 0.3 "
    flags += "--lighting wide --background-dir bg --background-share 0.5 --elevation-dist street --stretch 0.1"
    got = synth_config(ap.parse_args(["data", "synth", *flags.split()]))
    assert got == SynthConfig(
        categories=("car", "boat"),
        n_train=3,
        n_test=1,
        scale=0.25,
        seed=2,
        max_instances=5,
        procedural=True,
        elevation_mean_deg=7.0,
        elevation_std_deg=5.0,
        elevation_range_deg=(0.0, 15.0),
        body_colour_jitter=0.1,
        blur_max=1.0,
        noise_max=2.0,
        jpeg_quality_min=80,
        lamps=True,
        car_models=("torcs", "smarts"),
        body_paint=0.5,
        body_hsv_jitter=0.2,
        body_pattern=0.1,
        specular_max=0.3,
        lighting="wide",
        background_dir="bg",
        background_share=0.5,
        elevation_dist="street",
        stretch_max=0.1,
    )
    with pytest.raises(SystemExit):
        ap.parse_args(["data", "synth", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"focal 3000; default {SynthConfig().scale})" in text and "--lighting {default,wide}" in text
    with pytest.raises(SystemExit):
        ap.parse_args(["data", "synth", "--lighting", "sun"])
    assert "must be one of ['default', 'wide'], got 'sun'" in capsys.readouterr().err


def test_demo_and_kitti_protocol_options_are_their_settings_classes(capsys, tmp_path, monkeypatch):
    """`nvsm demo`'s options are generated from nvsm.configs.demo.DemoSettings and `nvsm kitti-protocol`'s
    (besides --data) from nvsm.configs.kitti_protocol.ProtocolSettings: each field's flag, help text and
    default; not given, they leave the classes' defaults, which the command passes on (run_demo,
    run_demo_real, run_protocol get exactly the default settings)."""
    import dataclasses

    import nvsm.demo
    import nvsm.demo_real
    import nvsm.kitti_protocol
    from nvsm.cli.experiments import demo_settings
    from nvsm.configs.demo import DEMO_OPTIONS, DemoSettings
    from nvsm.configs.kitti_protocol import PROTOCOL_OPTIONS, ProtocolSettings
    from nvsm.settings import _fmt_default, default_of, override_values

    ap = build_parser()
    assert demo_settings(ap.parse_args(["demo"])) == DemoSettings()
    flags = "--out o --real --real-pool p --data d --quick --shots 3 --seed 2 --device cuda"
    assert demo_settings(ap.parse_args(["demo", *flags.split()])) == DemoSettings(
        out="o", real=True, real_pool="p", data="d", quick=True, shots=3, seed=2, device="cuda"
    )
    for cmd, cls, names in (
        ("demo", DemoSettings, DEMO_OPTIONS),
        ("kitti-protocol", ProtocolSettings, PROTOCOL_OPTIONS),
    ):
        with pytest.raises(SystemExit):
            ap.parse_args([cmd, "--help"])
        text = "".join(capsys.readouterr().out.split())  # argparse wraps lines at spaces and hyphens
        for f in dataclasses.fields(cls):
            if f.name in names:
                assert f"--{f.name.replace('_', '-')}" in text
                shown = f.metadata["help"].replace("{default}", _fmt_default(default_of(f)))  # the class's default
                assert "".join(shown.split()) in text, f.name
    with pytest.raises(SystemExit):
        ap.parse_args(["demo", "--shots", "0"])
    assert "must be >= 1, got 0" in capsys.readouterr().err
    args = ap.parse_args(["kitti-protocol", "--data", "k"])
    assert ProtocolSettings(**override_values(args, ProtocolSettings, PROTOCOL_OPTIONS)) == ProtocolSettings()

    seen = {}

    def fake(name):
        def run(*a, **kw):
            seen[name] = (a, kw)
            report = tmp_path / f"{name}.md"
            report.write_text("report")
            return report

        return run

    monkeypatch.setattr(nvsm.demo, "run_demo", fake("demo"))
    monkeypatch.setattr(nvsm.demo_real, "run_demo_real", fake("real"))
    monkeypatch.setattr(nvsm.kitti_protocol, "run_protocol", fake("protocol"))
    assert main(["demo", "--no-progress"]) == main(["demo", "--real", "--no-progress"]) == 0
    assert main(["kitti-protocol", "--data", "k", "--no-progress"]) == 0
    kw = {k: v for k, v in seen["demo"][1].items() if k != "progress"}
    assert DemoSettings.given(**kw) == DemoSettings()
    kw = {k: v for k, v in seen["real"][1].items() if k != "progress"}
    assert DemoSettings.given(real=True, **kw) == DemoSettings(real=True)
    (data, out), kw = seen["protocol"]
    kw = {k: v for k, v in kw.items() if k not in ("progress", "command")}
    assert data == "k" and ProtocolSettings(out=out, **kw) == ProtocolSettings()
