"""Presets: the paper's defaults, layering, and errors that name the key."""

import pytest

from fleet.config import ConfigError, load_config


def test_defaults_are_the_papers():
    config = load_config()
    assert (config.camera.width, config.camera.height) == (320, 240)  # Table I
    assert config.camera.hfov_deg == pytest.approx(70.0)
    assert (config.query.canny_low, config.query.canny_high) == (50.0, 110.0)  # Table I
    assert config.query.min_edge_fraction == pytest.approx(0.025)  # Table IV
    assert (config.map.dilation_px, config.map.dilation_floor) == (5, 30)  # Table I
    assert config.map.grid_m == pytest.approx(0.2)


def test_presets_and_overrides_layer():
    small = load_config("test-small")
    assert (small.camera.width, small.camera.height) == (64, 48)
    assert small.camera.hfov_deg == pytest.approx(70.0)  # inherited from default.toml
    changed = load_config("test-small", map={"grid_m": 0.8})
    assert changed.map.grid_m == pytest.approx(0.8)
    assert changed.replace(camera={"width": 80}).camera.width == 80


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"camera": {"hfov_degs": 70.0}}, "camera.hfov_degs"),
        ({"camera": {"width": "320"}}, "camera.width"),
        ({"camera": {"width": 320.5}}, "camera.width"),
        ({"map": {"grid_m": True}}, "map.grid_m"),
        ({"map": {"grid_m": -0.1}}, "map.grid_m"),
        ({"robots": {"radius_m": 0.3}}, "robots"),
        ({"map": 3}, "map"),
    ],
)
def test_wrong_keys_and_types_name_the_key(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(**overrides)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_config("no-such-preset")
    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\nwidth = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    typo = tmp_path / "typo.toml"
    typo.write_text("[camera]\nwdth = 640\n")
    with pytest.raises(ConfigError, match=r"camera\.wdth"):
        load_config(typo)
