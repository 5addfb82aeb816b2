from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from pydantic import BaseModel

from labcore.config import ConfigInvalid, flags, load
from plc_emulator.config import EmulatorConfig


def test_layers_defaults_file_env_cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "lab.toml"
    f.write_text(
        "[plc]\nport = 1502\nunit = 3\nscan_ms = 50\n[plc.plant]\ntau_m_s = 3.0\n", encoding="utf-8"
    )
    cfg = load(EmulatorConfig, section="plc", path=f)
    assert (cfg.port, cfg.unit, cfg.scan_ms, cfg.plant.tau_m_s, cfg.speed) == (
        1502,
        3,
        50,
        3.0,
        1.0,
    )
    monkeypatch.setenv("TANKLAB_PLC_UNIT", "9")
    monkeypatch.setenv("TANKLAB_PLC_PLANT__TAU_M_S", "4.5")
    cfg = load(EmulatorConfig, section="plc", path=f)
    assert (cfg.unit, cfg.plant.tau_m_s, cfg.port) == (9, 4.5, 1502)
    cfg = load(EmulatorConfig, section="plc", path=f, overrides={"unit": 11, "port": None})
    assert (cfg.unit, cfg.port) == (11, 1502)  # None means "flag not given"


def test_frozen_and_strict() -> None:
    cfg = EmulatorConfig()
    with pytest.raises(ValueError, match="frozen"):
        cfg.port = 1  # type: ignore[misc]
    with pytest.raises(ConfigInvalid, match=r"plc\.scan_msec"):
        load(EmulatorConfig, section="plc", overrides={"scan_msec": 5})


def test_every_field_is_described() -> None:
    def walk(model: type) -> None:
        for name, field in model.model_fields.items():  # type: ignore[attr-defined]
            assert field.description, f"{model.__name__}.{name} has no description"
            ann = field.annotation
            if isinstance(ann, type) and hasattr(ann, "model_fields"):
                walk(ann)

    walk(EmulatorConfig)


def test_flags_are_the_namespace_attributes_named_like_fields() -> None:
    class Model(BaseModel):
        port: int = 1
        speed: float = 1.0

    ns = argparse.Namespace(port=502, speed=None, config=None, command="serve")
    assert flags(Model, ns) == {"port": 502, "speed": None}
    assert load(Model, section="x", overrides=flags(Model, ns)) == Model(port=502)
