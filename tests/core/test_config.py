from pathlib import Path

import pytest

from errloop.core.runtime.config import ConfigError, SessionConfig, load_config, parse_config

ROOT = Path(__file__).resolve().parents[2]


def test_defaults_are_the_papers_values():
    c = SessionConfig()
    assert (c.training.trials, c.training.error_rate, c.training.inter_move_s) == (600, 0.25, 2.5)
    assert c.training.orientations == ["horizontal", "vertical", "horizontal", "vertical"]
    assert (c.testing.trials, c.testing.route_trials, c.testing.grid_radius) == (600, 500, 3)
    assert (c.learning.alpha, c.learning.gamma, c.learning.gamma_after_best) == (0.7, 0.5, 0.9)
    assert (c.learning.epsilon, c.learning.epsilon_after_best) == (0.4, 0.2)
    assert c.calibration.delays_s == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    assert c.feedback.vibration_s == 1.0


def test_shipped_sim_config_is_valid():
    config = load_config(ROOT / "configs" / "sim.toml")
    assert config.devices.amplifier.startswith("sim://")


def problems(text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(text, source="x.toml")
    return info.value.problems


def test_unknown_key_names_line_and_suggests():
    (p,) = problems("[session]\nseed = 1\n\n[training]\ntrails = 10\n")
    assert p.startswith("x.toml:5: ") and "'trails'" in p and "did you mean 'trials'" in p


def test_unknown_section():
    (p,) = problems("[sesion]\nseed = 1\n")
    assert p.startswith("x.toml:1: ") and "did you mean 'session'" in p


def test_wrong_type_and_range_all_reported():
    ps = problems('[training]\ntrials = "many"\nerror_rate = 1.5\n[session]\ncondition = "X"\n')
    assert len(ps) == 3
    assert ps[0].startswith("x.toml:2: ") and "expected an integer, got string 'many'" in ps[0]
    assert ps[1].startswith("x.toml:3: ") and "above the maximum 1.0" in ps[1]
    assert ps[2].startswith("x.toml:5: ") and "'X' is not one of 'V', 'VT'" in ps[2]


def test_bool_is_not_an_int_and_lists_are_checked():
    ps = problems("[session]\nseed = true\n[calibration]\ndelays_s = [0.1, \"a\"]\n")
    assert "expected an integer, got boolean True" in ps[0]
    assert "item 1: expected a number" in ps[1]


def test_cross_field_checks():
    ps = problems("[training]\ngrid_length = 6\n[testing]\ntrials = 10\nroute_trials = 20\n")
    assert any("must be odd" in p and p.startswith("x.toml:2:") for p in ps)
    assert any("exceeds testing.trials" in p and p.startswith("x.toml:5:") for p in ps)


def test_toml_syntax_error_has_position():
    (p,) = problems("[session\nseed = 1\n")
    assert "not valid TOML" in p and "line 1" in p


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "absent.toml")


def test_ints_accepted_for_floats():
    config = parse_config("[training]\ninter_move_s = 3\n")
    assert config.training.inter_move_s == 3.0 and isinstance(config.training.inter_move_s, float)
