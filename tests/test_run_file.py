"""A run file's layout (nvsm.run_file): the settings by section as JSON values, the method's own
section and the pool, the same for RunConfig.to_dict and the engine's config.yaml."""

from pathlib import Path

from nvsm.config import RunConfig
from nvsm.configs.nvsm import NVSMConfig
from nvsm.configs.train import TrainConfig
from nvsm.run_file import run_file_sections
from nvsm.settings import section_fields


def test_the_sections_hold_every_setting_as_json_values():
    cfg = TrainConfig(data=Path("data/x"), category="car", method="nvsm", shots=3)
    out = run_file_sections(cfg, NVSMConfig(rounds=2), {"unlabelled": Path("photos"), "unlabelled_split": "train"})
    sections = section_fields(TrainConfig)
    assert list(out) == ["method", *sections, "nvsm", "pool"] and out["method"] == "nvsm"
    assert out["data"]["data"] == "data/x" and out["data"]["shots"] == 3  # a path becomes its string
    in_sections = {name for k, v in out.items() if k in sections for name in v}
    assert set(TrainConfig.__dataclass_fields__) - in_sections == {"method"}  # the top-level key
    assert out["nvsm"]["rounds"] == 2 and isinstance(out["nvsm"]["elevation_offsets_deg"], list)  # tuples: lists
    assert out["pool"] == {"unlabelled": "photos", "unlabelled_split": "train"}
    assert "pool" not in run_file_sections(cfg, pool={"unlabelled": None, "unlabelled_split": "train"})


def test_a_run_config_writes_this_layout_under_its_own_method_name():
    cfg = TrainConfig(data="data/x", category="car", method="nvsm")
    run = RunConfig("nvsm", cfg, NVSMConfig(), {"unlabelled": "photos", "unlabelled_split": "test"})
    assert run.to_dict() == run_file_sections(cfg, NVSMConfig(), run.pool)
    other = RunConfig("nemo", TrainConfig(data="data/x", category="car"))
    assert other.to_dict() == run_file_sections(other.train) and other.to_dict()["method"] == "nemo"
    assert run_file_sections(cfg, method="selftrain")["method"] == "selftrain"
