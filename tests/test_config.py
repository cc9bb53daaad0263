"""GridConfig: defaults are the paper's, bad values are refused naming the field, files round-trip."""

from __future__ import annotations

import pytest

from gridgen.config import ConfigError, GridConfig, load_config


def test_defaults_are_the_papers():
    c = GridConfig()
    assert c.grid.size == 128 and c.grid.resolution_m == pytest.approx(1 / 3)
    assert (c.masses.occupied, c.masses.free, c.masses.ego) == (0.95, 0.95, 1.0)
    assert (c.aging.alpha, c.aging.period_s) == (0.9, 0.1)
    assert c.ground.method == "mrf" and c.ground.mrf_cell_m == 0.4 and c.ground.mrf_threshold_m == 0.3
    assert c.free_space.method == "ray" and c.free_space.reference_rays == 508
    assert c.grid.frame_mode == "vehicle"


def test_toml_round_trip(tmp_path):
    c = GridConfig().with_overrides(
        {"grid.frame_mode": "world", "ground.method": "ransac", "ego.footprint": "false"}
    )
    path = tmp_path / "grid.toml"
    path.write_text(c.to_toml())
    back = load_config(path)
    assert back == c and back.digest() == c.digest()
    assert GridConfig.from_json(c.to_json()) == c


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"grid.size": 7}, "grid.size"),
        ({"grid.frame_mode": "map"}, "grid.frame_mode"),
        ({"masses.free": 1.5}, "masses.free"),
        ({"aging.alpha": -0.1}, "aging.alpha"),
        ({"ground.method": "magic"}, "ground.method"),
        ({"free_space.method": "cone"}, "free_space.method"),
        ({"grid.resolution_m": "abc"}, "grid.resolution_m"),
        ({"ego.box_x_min_m": 5.0}, "ego.box_x_min_m"),
        ({"grid.nope": 1}, "grid.nope"),
        ({"nosection.x": 1}, "nosection"),
    ],
)
def test_bad_values_name_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        GridConfig().with_overrides(overrides)


def test_bad_file_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[grid]\nsize = 9\n")
    with pytest.raises(ConfigError, match="bad.toml.*grid.size"):
        load_config(path)
    path.write_text("not = [toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "missing.toml")


def test_digest_changes_with_any_field():
    base = GridConfig()
    assert base.digest() != base.with_overrides({"masses.occupied": 0.9}).digest()
