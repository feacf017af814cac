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


# --- hostile values and files (issue 25): every key has a range, and the error names key and range ---


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"ekf": {"delay_slots": 10**6}}, r"ekf\.delay_slots: must be in \[1, 200\], got 1000000"),  # was 7 TiB
        ({"ekf": {"predict_hz": 1e9}}, r"ekf\.predict_hz: must be in \[1, 100\]"),
        ({"ekf": {"predict_hz": 1e-300}}, r"ekf\.predict_hz: must be in \[1, 100\]"),  # a step of 1e300 s
        ({"ekf": {"odometry_hz": 5e-324}}, r"ekf\.odometry_hz: must be in \[1, 1000\]"),
        ({"camera": {"width": 2**40}}, r"camera\.width: must be in \[8, 4096\]"),
        ({"map": {"grid_m": 1e-300}}, r"map\.grid_m: must be in \[0\.01, 10\]"),
        ({"ekf": {"vgm_xy_std_m": 1e-300}}, r"ekf\.vgm_xy_std_m: must be in \[0\.0001, 100\]"),
        ({"occupancy": {"resolution_m": 10**400}}, r"occupancy\.resolution_m: must be finite"),  # not OverflowError
        ({"camera": {"hfov_deg": 10.0, "width": 4096, "height": 4096}}, r"camera\.width/height/hfov_deg: make "
                                                                        r"templates of \d+ bytes"),
        ({"map": {"exclude_kinds": ["door"] * 100_000}}, r"map\.exclude_kinds: holds 100000 items"),
    ],
)
def test_absurd_magnitudes_are_refused_naming_key_and_range(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(**overrides)


def test_every_number_and_list_key_has_a_range_that_its_ends_keep():
    import dataclasses

    from fleet.config import RANGES, Config

    config = load_config()
    keys = {f"{s.name}.{f.name}": getattr(getattr(config, s.name), f.name)
            for s in dataclasses.fields(Config) for f in dataclasses.fields(getattr(config, s.name))}
    numbers = {k for k, v in keys.items() if isinstance(v, (int, float, tuple)) and not isinstance(v, bool)}
    assert numbers == set(RANGES)  # str and bool keys have their choices in the type
    for key, bounds in RANGES.items():
        section, name = key.split(".")
        assert keys[key] in bounds if not isinstance(keys[key], tuple) else len(keys[key]) in bounds, key
        if isinstance(keys[key], tuple):
            continue
        for outside in (bounds.low - 1, bounds.high + 1) + ((bounds.low,) if bounds.ends[0] == "(" else ()) + (
                (bounds.high,) if bounds.ends[1] == ")" else ()):
            value = int(outside) if isinstance(keys[key], int) else float(outside)
            with pytest.raises(ConfigError, match=rf"{key}: must be in [\[(]"):
                load_config(**{section: {name: value}})


def test_a_toml_file_that_nests_too_deep_or_is_huge_is_refused_with_little_memory(tmp_path):
    import tracemalloc

    deep = tmp_path / "deep.toml"
    deep.write_text("[camera]\nwidth = " + "[" * 5000 + "]" * 5000 + "\n")  # was a RecursionError
    with pytest.raises(ConfigError, match=r"deep\.toml nests arrays or inline tables too deep"):
        load_config(deep)
    huge = tmp_path / "huge.toml"
    huge.write_text("# " + "x" * (20 << 20) + "\n[camera]\nwidth = 64\n")  # was read and parsed: 60 MB
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match=r"huge\.toml is over 1048576 bytes"):
            load_config(huge)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, peak
