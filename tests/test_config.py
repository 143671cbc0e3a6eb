"""Config layering and validation."""

import pytest

from jacreg.config import PRESETS, blur_schedule, dump_yaml, load_config, resolve
from jacreg.errors import ConfigError


def test_defaults_fill_every_key():
    config = resolve({})
    assert config.mode == "global"
    assert config.stop.patience == 10 and config.stop.max_iterations == 500
    assert config.optimize.step == 0.3


def test_thesis_preset_layers_under_the_file():
    config = resolve({"preset": "thesis", "optimize": {"step": 0.75}})
    assert config.optimize.fold_guard is False  # from the preset
    assert config.preprocess.blur.count == 32
    assert config.optimize.step == 0.75  # the file wins over the preset
    assert set(PRESETS) >= {"thesis", "default"}


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"optimze": {}}, "unknown config key 'optimze' (did you mean 'optimize'?)"),
        ({"optimize": {"stpe": 1}}, "did you mean 'optimize.step'?"),
        ({"optimize": {"step": -1}}, "config key 'optimize.step'"),
        ({"mode": "sideways"}, "config key 'mode'"),
        ({"stop": {"patience": "many"}}, "config key 'stop.patience'"),
        ({"preprocess": 3}, "'preprocess' must be a mapping"),
        ({"preset": "thesys"}, "did you mean 'thesis'?"),
        ({"multiscale": {"schedule": [4, -1]}}, "config key 'multiscale.schedule[1]'"),
    ],
)
def test_bad_configs_name_the_key(raw, message):
    with pytest.raises(ConfigError, match=None) as info:
        resolve(raw)
    assert message in str(info.value)


def test_set_overrides_take_dotted_paths_and_yaml_values():
    config = resolve({}, ["optimize.regularization.weight=0", "multiscale.enabled=false",
                          "stop.tol=1e-4"])
    assert config.optimize.regularization.weight == 0
    assert config.multiscale.enabled is False
    assert config.stop.tol == 1e-4
    with pytest.raises(ConfigError, match="did you mean 'stop.patience'"):
        resolve({}, ["stop.patiense=3"])


def test_relative_paths_resolve_against_the_config_folder(write_config, tmp_path):
    path = write_config({"reference": "a.png", "matching": "sub/b.png"})
    config = load_config(path)
    assert config.reference == str(tmp_path / "a.png")
    assert config.matching == str(tmp_path / "sub" / "b.png")


def test_resolved_config_round_trips(write_config, tmp_path):
    import yaml

    config = resolve({"preset": "thesis", "mode": "local-rigid"})
    again = resolve(yaml.safe_load(dump_yaml(config)))
    assert again == config


@pytest.mark.parametrize(
    ("settings", "expected"),
    [
        ({"multiscale": {"enabled": False}}, [32]),
        ({}, [32, 28, 24, 20, 16, 12, 8, 4, 0]),
        ({"multiscale": {"step": 10}}, [32, 22, 12, 2, 0]),
        ({"multiscale": {"schedule": "halving"}}, [32, 16, 8, 4, 2, 1, 0]),
        ({"multiscale": {"schedule": [5, 2, 0]}}, [5, 2, 0]),
    ],
)
def test_blur_schedule(settings, expected):
    # on the thesis's blur count 32, whose step defaults to max(1, 32 // 8) = 4
    assert blur_schedule(resolve({"preset": "thesis", **settings})) == expected


def test_default_schedule():
    assert blur_schedule(resolve({})) == list(range(64, 0, -4)) + [0]


def test_malformed_yaml_is_one_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("mode: [global\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="malformed YAML at line"):
        load_config(path)
    path.write_text("- a\n- b\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(path)


def test_dotted_keys_in_a_file_are_nested():
    config = resolve({"stop.patience": 3, "optimize": {"regularization.weight": 0.5}})
    assert config.stop.patience == 3
    assert config.optimize.regularization.weight == 0.5
    with pytest.raises(ConfigError, match="did you mean 'stop.patience'"):
        resolve({"stop.patiense": 3})
