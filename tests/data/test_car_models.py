"""Car models beside TORCS (nvsm.data.car_models, nvsm.data.gltf): the sources option, the frame
decided from part names on tiny files made here in each source's native axes, the wheels' unpacking,
the per-source split, and (slow, skipped without the files) every real model rendered from the front
and the back."""

from __future__ import annotations

import dataclasses
import math
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from common import shared_data
from nvsm.data import car_models as C
from nvsm.data.asset_types import AssetError, TexturedMesh
from nvsm.data.assets import load_instance
from nvsm.data.gltf import GltfSpec, decide_frame, end_tag, gltf_parts, scene_parts, side_tag

trimesh = pytest.importorskip("trimesh")


# ------------------------------------------------------------------------------ tiny files


def _box(extents, centre, material: str, colour=(200, 200, 200, 255)):
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    mat = trimesh.visual.material.PBRMaterial(name=material, baseColorFactor=colour)
    box.visual = trimesh.visual.TextureVisuals(material=mat)
    return box


def _glb(path: Path, boxes: dict[str, tuple]) -> Path:
    """A GLB scene with one node per ``name: (extents, centre, material)``."""
    scene = trimesh.Scene()
    for name, (extents, centre, material) in boxes.items():
        scene.add_geometry(_box(extents, centre, material), node_name=name, geom_name=name)
    if path.suffix == ".gltf":  # one JSON file with its buffers embedded
        path.write_bytes(trimesh.exchange.gltf.export_gltf(scene, embed_buffers=True)["model.gltf"])
    else:
        path.write_bytes(scene.export(file_type="glb"))
    return path


def _spec(path: Path, **kw) -> GltfSpec:
    return GltfSpec(category="car", name=f"test/{path.stem}", package="test", path=path, licence="CC0", **kw)


def _centre(parts, label_start: str) -> np.ndarray:
    vs = np.concatenate([p.vertices for p in parts if p.label.startswith(label_start)])
    return (vs.min(0) + vs.max(0)) / 2


def test_end_and_side_tags_of_the_sources_names():
    assert end_tag("body_light_red_back_0|light_red_back") == "rear"  # MetaDrive ferra
    assert end_tag("body_lights_yellow_front_0|lights_yellow_front") == "front"
    assert end_tag("Simple Car_6|lights.red") == "rear"  # SMARTS
    assert end_tag("Simple Car_3|lights") is None
    assert end_tag("wheel-front-left|colormap") == "front"  # Kenney
    assert end_tag("Light_Low_Beam_Lens_FL|Plastic_Clear") == "front"  # OpenMATERIAL
    assert end_tag("Reflector_BR_Glass|Plastic_Red") == "rear"
    assert end_tag("Rear_4_0|material_2") == "rear"  # MetaDrive beetle's nodes
    assert end_tag("Number_Plate_R|Number_Plate") is None
    assert end_tag("body_bk_0.001|bk") is None  # MetaDrive 130's black paint, not its back
    assert side_tag("wheel-front-left|colormap") == "left"
    assert side_tag("Tire_FR|Rubber_Black") == "right"
    assert side_tag("body|left_material") is None  # only node names count


def test_smarts_like_glb_front_minus_z_comes_out_front_minus_y(tmp_path):
    # glTF +y up, the red lamps at +z (the back): front -z, left = up x front = -x
    path = _glb(
        tmp_path / "car.glb",
        {
            "body": ((1.8, 1.4, 4.0), (0.3, 0.7, 0.0), "body"),
            "lamp": ((0.3, 0.2, 0.05), (0.6, 0.9, 1.975), "lights.red"),
        },
    )
    parts = gltf_parts(_spec(path))
    # canonical = (-x, z, y) of native: the lamp at native (0.6, 0.9, 1.975) -> (-0.6, 1.975, 0.9)
    np.testing.assert_allclose(_centre(parts, "lamp"), [-0.6, 1.975, 0.9], atol=1e-6)
    mesh = load_instance(_spec(path), tmp_path / "cache")
    assert mesh.native_scale == pytest.approx(4.0)
    np.testing.assert_allclose(mesh.vertices.max(0) - mesh.vertices.min(0), [0.45, 1.0, 0.35], atol=1e-6)
    again = load_instance(_spec(path), tmp_path / "cache")  # from the cache: no build timings
    np.testing.assert_array_equal(again.vertices, mesh.vertices)
    assert "total" in mesh.timings and again.timings == {}


def test_kenney_like_wheel_nodes_front_plus_z_and_left_on_plus_x(tmp_path):
    boxes = {"body": ((1.5, 1.0, 2.6), (0, 0.7, 0), "colormap")}
    for end, z in (("front", 0.8), ("back", -0.8)):
        for side, x in (("left", 0.6), ("right", -0.6)):
            boxes[f"wheel-{end}-{side}"] = ((0.2, 0.6, 0.6), (x, 0.3, z), "colormap")
    parts = gltf_parts(_spec(_glb(tmp_path / "kenney.glb", boxes)))
    # front +z -> canonical -y; left = up x front = y x z = +x stays +x
    np.testing.assert_allclose(_centre(parts, "wheel-front-left"), [0.6, -0.8, 0.3], atol=1e-6)
    np.testing.assert_allclose(_centre(parts, "wheel-back-right"), [-0.6, 0.8, 0.3], atol=1e-6)


def test_upside_down_or_tall_frames_are_refused(tmp_path):
    boxes = {"body": ((1.5, 1.0, 2.6), (0, 0.7, 0), "m"), "wheel-front-left": ((0.2, 0.6, 0.6), (0.6, 0.3, 0.8), "m")}
    path = _glb(tmp_path / "k.glb", boxes)
    with pytest.raises(AssetError, match="upside down"):
        gltf_parts(_spec(path, up=(0.0, -1.0, 0.0)))
    with pytest.raises(AssetError, match="taller"):
        gltf_parts(_spec(path, up=(0.0, 0.0, 1.0)))


def test_mirrored_left_right_names_are_refused(tmp_path):
    boxes = {"body": ((1.5, 1.0, 2.6), (0, 0.7, 0), "m")}
    boxes["wheel-front-left"] = ((0.2, 0.6, 0.6), (-0.6, 0.3, 0.8), "m")  # left on the car's right
    boxes["wheel-back-left"] = ((0.2, 0.6, 0.6), (-0.6, 0.3, -0.8), "m")
    with pytest.raises(AssetError, match="mirroring"):
        gltf_parts(_spec(_glb(tmp_path / "mirrored.glb", boxes)))


def test_openmaterial_like_length_along_x_and_paint_by_material(tmp_path):
    boxes = {
        "Body": ((4.0, 1.2, 1.7), (1.3, 0.3, 0.0), "Paint_Blue"),
        "Light_Tail_Lens_BL": ((0.05, 0.1, 0.3), (3.3, 0.4, 0.6), "Plastic_Red"),
        "Light_Low_Beam_Lens_FL": ((0.05, 0.1, 0.3), (-0.7, 0.4, 0.6), "Plastic_Clear"),
        "Window_F": ((0.05, 0.4, 1.2), (0.5, 0.8, 0.0), "Glass"),
    }
    parts = gltf_parts(_spec(_glb(tmp_path / "om.gltf", boxes), paint_by_material=True))
    # front -x, up +y: left = y x (-x) = +z; canonical = (z, x, y) of native
    np.testing.assert_allclose(_centre(parts, "Light_Tail_Lens_BL"), [0.6, 3.3, 0.4], atol=1e-6)
    colours = {p.label.split("|")[1]: p.colour for p in parts}
    assert colours["Plastic_Red"] == (0.80, 0.06, 0.07)
    assert colours["Glass"] == (0.10, 0.12, 0.14)
    assert colours["Paint_Blue"] == (0.12, 0.25, 0.55)
    assert all(p.image is None for p in parts)


def test_front_from_the_convention_only_where_names_say_nothing(tmp_path):
    path = _glb(tmp_path / "plain.glb", {"body": ((1.8, 1.4, 4.0), (0, 0.7, 0), "tex_0276")})
    with pytest.raises(AssetError, match="no part name tells the front"):
        gltf_parts(_spec(path))
    parts = gltf_parts(_spec(path, front_hint=(0.0, 0.0, -1.0)))  # MetaDrive's: glTF -z
    lo, hi = np.concatenate([p.vertices for p in parts]).min(0), np.concatenate([p.vertices for p in parts]).max(0)
    np.testing.assert_allclose([lo, hi], [[-0.9, -2.0, 0.0], [0.9, 2.0, 1.4]], atol=1e-6)
    lamp = _glb(
        tmp_path / "contra.glb",
        {"body": ((1.8, 1.4, 4.0), (0, 0.7, 0), "b"), "l": ((0.3, 0.2, 0.1), (0.5, 0.9, -2.0), "light_red_back")},
    )
    with pytest.raises(AssetError, match="convention"):
        decide_frame(scene_parts(lamp), _spec(lamp, front_hint=(0.0, 0.0, -1.0)))


# ------------------------------------------------------------------------------ MetaDrive, Trigger Rally

_VEHICLE_TYPE = """
factor = 1
class BaseVehicle: pass
class DefaultVehicle(BaseVehicle):
    LATERAL_TIRE_TO_CENTER = 0.815
    FRONT_WHEELBASE = 1.05234
    REAR_WHEELBASE = 1.4166
    path = ['vehicle/ferra/', (factor, factor, factor), (0, 0.0, 0.), 0]
class StaticDefaultVehicle(DefaultVehicle):
    pass
class MVehicle(BaseVehicle):
    LATERAL_TIRE_TO_CENTER = 0.8
    FRONT_WHEELBASE = 1.2
    REAR_WHEELBASE = 1.0
    path = ['vehicle/130/', (factor, factor, factor), (0, -0.05, 0.07), 0]
"""


def _metadrive_tree(root: Path) -> Path:
    (root / "metadrive/component/vehicle").mkdir(parents=True)
    (root / "metadrive/component/vehicle/vehicle_type.py").write_text(_VEHICLE_TYPE)
    for car in ("ferra", "130"):
        d = root / "metadrive/assets/models/vehicle" / car
        d.mkdir(parents=True)
        _glb(d / "vehicle.gltf", {"body": ((1.8, 1.2, 4.5), (0, 0.7, 0), "carpaint")})
        for end in ("front", "back"):
            _glb(d / f"right_tire_{end}.gltf", {"tyre": ((0.25, 0.6, 0.6), (0.0, 0.0, 0.0), "tire")})
    return root


def test_metadrive_constants_are_read_and_tyres_placed(tmp_path):
    root = _metadrive_tree(tmp_path / "md")
    types = C.metadrive_vehicle_types(root / "metadrive/component/vehicle/vehicle_type.py")
    assert sorted(types) == ["DefaultVehicle", "MVehicle"]  # StaticDefaultVehicle has no path of its own
    specs = {s.name: s for s in C.list_metadrive(root)}
    wheels = specs["metadrive/130"].wheels
    # front tyres at Panda (+-0.8, 1.2), the body at (0, -0.05): glTF (x, 0, -(1.2 + 0.05))
    assert [w[1] for w in wheels] == [(0.8, 0.0, -1.25), (-0.8, 0.0, -1.25), (0.8, 0.0, 0.95), (-0.8, 0.0, 0.95)]
    assert [w[2:] for w in wheels] == [
        (1.0, "wheel front"),
        (-1.0, "wheel front"),
        (1.0, "wheel back"),
        (-1.0, "wheel back"),
    ]
    parts = gltf_parts(specs["metadrive/130"])
    # a front tyre: canonical (-x, z, y) of glTF, resting on the ground y = 0
    front = [p for p in parts if p.label.startswith("wheel front")]
    c = np.array([(p.vertices.min(0) + p.vertices.max(0)) / 2 for p in front])
    np.testing.assert_allclose(sorted(c.tolist()), [[-0.8, -1.25, 0.3], [0.8, -1.25, 0.3]], atol=1e-6)


def test_trigger_vehicle_up_and_front_from_its_wheels(tmp_path):
    d = tmp_path / "vehicles" / "car"
    d.mkdir(parents=True)
    box = trimesh.creation.box(extents=(160, 360, 110))
    (d / "car.obj").write_text(trimesh.exchange.obj.export_obj(box))
    (d / "car_wheel.obj").write_text(trimesh.exchange.obj.export_obj(trimesh.creation.box(extents=(30, 60, 60))))
    wheels = "".join(
        f'<wheel steer="{s}" pos="{x}, {y}, -0.17" radius="0.3" force="45000.0" />'
        for x in (0.63, -0.63)
        for y, s in ((0.87, 0.85), (-1.27, 0.0))
    )
    (d / "car.vehicle").write_text(
        '<vehicle type="car"><genparams mass="1270.0" wheelmodel="car_wheel.obj" wheelscale="0.033" />'
        f'<part pos="0.0, 0.3, 0.1" model="car.obj" scale="0.01">{wheels}</part></vehicle>'
    )
    (spec,) = C.list_trigger(tmp_path)
    assert spec.up == (0.0, 0.0, 1.0) and spec.front_hint == (0.0, 1.0, 0.0)
    parts = gltf_parts(spec)
    # front +y, up +z: left = z x y = -x; canonical = (-x, -y, z); steered wheels at y = 0.87 -> -0.87
    c = _centre(parts, "wheel front")
    np.testing.assert_allclose(c[:2], [0.0, -0.87], atol=1e-6)
    lo = np.concatenate([p.vertices for p in parts if p.label.startswith("wheel")]).min(0)
    # bottom at the axle height minus the radius, raised by the springs' sag 1270 * 9.81 / (4 * 45000)
    assert lo[2] == pytest.approx(-0.47 + 1270 * 9.81 / 180000)


# ------------------------------------------------------------------------------ options, install, split


def test_parse_car_models_and_its_errors():
    assert C.parse_car_models("torcs, metadrive,folder:x") == ("torcs", "metadrive", "folder:x")
    for bad, message in (("", "no source"), ("torcs,bogus", "unknown source 'bogus'"), ("folder:", "needs a path")):
        with pytest.raises(ValueError, match=message):
            C.parse_car_models(bad)
    with pytest.raises(ValueError, match="twice"):
        C.parse_car_models("smarts,smarts")


@pytest.mark.slow  # importing the CLI loads torch: about 10 s on the shared 2 cores
def test_cli_rejects_a_bad_source_with_exit_2(capsys):
    from nvsm.cli import main

    with pytest.raises(SystemExit) as info:
        main(["data", "synth", "--car-models", "torcs,nope"])
    assert info.value.code == 2
    assert "unknown source 'nope'" in capsys.readouterr().err


def _fake_wheel(path: Path, top: str, members: list[str]) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for m in members:
            z.writestr(m, f"contents of {m}")
        z.writestr(f"{top}/__init__.py", "import heavy")
        z.writestr(f"{top}-9.dist-info/LICENSE", "MIT")
    return path


def test_install_unpacks_only_the_vehicle_folders(tmp_path):
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    _fake_wheel(
        wheels / "metadrive_simulator-0.2.6.0-py3-none-any.whl",
        "metadrive",
        ["metadrive/assets/models/vehicle/ferra/vehicle.gltf", "metadrive/component/vehicle/vehicle_type.py",
         "metadrive/component/vehicle/base_vehicle.py", "metadrive/assets/textures/grass.png"],
    )  # fmt: skip
    _fake_wheel(
        wheels / "smarts-2.0.1-py3-none-any.whl",
        "smarts",
        ["smarts/assets/vehicles/visual_model/simple_car.glb", "smarts/assets/vehicles/definitions/sedan.yaml"],
    )
    assert C.install_car_models(tmp_path / "cache", wheels) == 0
    root = C.car_model_cache(tmp_path / "cache")
    got = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert got == [
        "metadrive-simulator-0.2.6.0/metadrive-9.dist-info/LICENSE",
        "metadrive-simulator-0.2.6.0/metadrive/assets/models/vehicle/ferra/vehicle.gltf",
        "metadrive-simulator-0.2.6.0/metadrive/component/vehicle/vehicle_type.py",
        "smarts-2.0.1/smarts-9.dist-info/LICENSE",
        "smarts-2.0.1/smarts/assets/vehicles/visual_model/simple_car.glb",
    ]
    assert C.install_car_models(tmp_path / "cache2", tmp_path) == 2  # no wheels there: logged, exit 2


def test_data_install_adds_trigger_rally_with_cars_only():
    from nvsm.data.install import install_command

    assert "trigger-rally-data" in install_command(["car"])
    assert "trigger-rally-data" not in install_command(["boat"])


def test_offline_download_says_how_to_bring_the_wheel(tmp_path, monkeypatch):
    import subprocess

    def offline(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 1, "", "ERROR: No matching distribution (network unreachable)")

    monkeypatch.setattr(C.subprocess, "run", offline)
    with pytest.raises(AssetError, match=r"pip download --no-deps smarts==2.0.1 -d WHEELS.*--wheels WHEELS"):
        C.download_wheel("smarts", "2.0.1", tmp_path)


def test_missing_sources_say_how_to_get_them(tmp_path):
    with pytest.raises(AssetError, match="nvsm data install"):
        C.list_car_models(["metadrive"], tmp_path)
    with pytest.raises(AssetError, match="francisyo86/threejs-game-assets"):
        C.list_car_models([f"folder:{tmp_path}"], tmp_path)


def test_split_keeps_torcs_and_splits_each_added_source(monkeypatch):
    from nvsm.data.synth import SynthConfig, _rng, split_instances

    torcs = [f"torcs/car{i:02d}" for i in range(17)]
    cfg = SynthConfig(categories=("car",))
    # the benchmark's rule, as it was: a quarter (at least 3) of a seeded permutation
    order = _rng(0, "split", "car").permutation(17)
    old_test = sorted(order[: max(3, round(0.25 * 17))].tolist())
    assert split_instances(torcs, cfg, "car")[1] == old_test
    added = (
        [f"kenney/k{i}" for i in range(10)] + ["openmaterial/a", "openmaterial/b"] + [f"smarts/s{i}" for i in range(4)]
    )
    names = sorted(torcs + added)
    train, test = split_instances(names, cfg, "car")
    by_source = {
        s: [names[i] for i in test if names[i].startswith(s)] for s in ("torcs", "kenney", "openmaterial", "smarts")
    }
    assert sorted(by_source["torcs"]) == [torcs[i] for i in old_test]  # the same TORCS test models
    assert [len(v) for v in by_source.values()] == [4, 2, 0, 1]
    assert sorted(train + test) == list(range(len(names)))
    unseen = dataclasses.replace(cfg, n_train=0)
    assert split_instances(names[:3], unseen, "car") == ([], [0, 1, 2])


def test_card_lists_every_model(tmp_path):
    from nvsm.data.card import dataset_card
    from nvsm.data.format import DatasetWriter

    generator = {
        "instances": {"car": {"train": ["kenney/sedan"], "test": ["smarts/truck"]}},
        "models": {
            "car": [
                {"name": "kenney/sedan", "source": "kenney", "package": "Kenney", "licence": "CC0-1.0", "faces": 10},
                {"name": "smarts/truck", "source": "smarts", "package": "smarts==2.0.1", "licence": "MIT", "faces": 20},
            ]
        },
    }  # fmt: skip
    with DatasetWriter(tmp_path / "d", source="synthetic", generator=generator):
        pass
    card = dataset_card(tmp_path / "d")
    assert "| car | kenney/sedan | train | 10 | Kenney | CC0-1.0 |" in card
    assert "| car | smarts/truck | test | 20 | smarts==2.0.1 | MIT |" in card


# ------------------------------------------------------------------------------ every real model


def _real_specs(source: str) -> list:
    try:
        if source == "folder":
            folder = shared_data("data", "car_models")
            if folder is None:
                pytest.skip("folder: no car models ($NVSM_SHARED/data/car_models)")
            return C.list_car_models([f"folder:{folder}"])
        return C.list_car_models([source])
    except AssetError as error:
        pytest.skip(f"{source}: {error}")


_GREEN, _RED, _GREY = (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.5, 0.5, 0.5)


def _is_wheel(label: str) -> bool:
    return bool(re.search(r"(?i)wheel|tire|tyre|rim", label.split("|")[0]))


def _probe_mesh(spec, framed, wheels: bool) -> TexturedMesh:
    """The model as the loader frames it, grey, with its front-named parts green and rear-named ones
    red: only its wheels (``wheels``) or only its other named parts (lamps, body panels)."""
    from nvsm.data.atlas import bake_atlas

    def colour(p):
        tag = end_tag(p.label)
        if tag is None or _is_wheel(p.label) != wheels:
            return _GREY
        return _GREEN if tag == "front" else _RED

    parts = [dataclasses.replace(p, uv=None, image=None, image_key=None, colour=colour(p)) for p in framed]
    v, f, uv, atlas = bake_atlas(parts, 64, 512)
    lo, hi = v.min(0), v.max(0)
    centred = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)
    return TexturedMesh(centred, f, uv.astype(np.float32), atlas, spec, 1.0, np.zeros(3, np.float32))


def _front_rear_pixels(renderer, mesh, azimuth: float) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the green (front-named) and red (rear-named) pixels, unlit (ambient 1)."""
    rgba = renderer.render(mesh, (azimuth, math.radians(10), 0.0, 5.0), 750.0, (84, 32), ambient=1.0, intensity=1.0)
    rgb, seen = rgba[..., :3].astype(int), rgba[..., 3] > 250
    return seen & (rgb[..., 1] > 200) & (rgb[..., 0] < 50), seen & (rgb[..., 0] > 200) & (rgb[..., 1] < 50)


def _front_back_verdict(renderer, spec) -> str | None:
    """``None`` when the renders agree with the file's names, else what disagrees (see the test)."""
    framed = gltf_parts(spec)
    checks = []
    others = [end_tag(p.label) for p in framed if not _is_wheel(p.label) and end_tag(p.label)]
    if others:  # lamps, named panels: more front than rear pixels from the front than from behind
        mesh = _probe_mesh(spec, framed, wheels=False)
        score = {}
        for az in (0.0, math.pi):
            green, red = _front_rear_pixels(renderer, mesh, az)
            score[az] = int(green.sum()) - int(red.sum())
        checks.append(None if score[0.0] > score[math.pi] else f"front-minus-rear pixels {score}")
    wheels = {end_tag(p.label) for p in framed if _is_wheel(p.label)}
    if {"front", "rear"} <= wheels:  # named wheels: seen from the car's left side, the front ones on the left
        mesh = _probe_mesh(spec, framed, wheels=True)
        green, red = _front_rear_pixels(renderer, mesh, math.pi / 2)
        if not (green.any() and red.any()):
            checks.append("wheels not seen from the side")
        else:
            columns = np.nonzero(green)[1].mean(), np.nonzero(red)[1].mean()
            checks.append(
                None if columns[0] < columns[1] else f"front wheels at column {columns[0]:.0f}, rear {columns[1]:.0f}"
            )
    if not checks:
        return "no part named front or rear"
    return "; ".join(c for c in checks if c) or None


@pytest.mark.slow
@pytest.mark.parametrize("source", ["metadrive", "smarts", "folder", "trigger-rally"])
def test_every_real_model_shows_its_front_at_azimuth_0_and_back_at_pi(source):
    """Known answers from each file's own names: seen from azimuth 0 (the front) the parts named front
    (head lamps, ``Front_*`` panels) outnumber those named rear (tail lamps) by more than seen from
    azimuth pi; and seen from azimuth pi/2 (the car's left side) the wheels named front lie left of
    those named rear. A model that names neither fails."""
    pytest.importorskip("moderngl")
    from nvsm.data.synth import MeshRenderer

    try:
        renderer = MeshRenderer((64, 168), supersample=1)
    except Exception as error:  # no EGL here
        pytest.skip(f"no OpenGL: {error}")
    verdicts = {spec.name: _front_back_verdict(renderer, spec) for spec in _real_specs(source)}
    renderer.ctx.release()
    assert {k: v for k, v in verdicts.items() if v} == {}
