"""The config written out (commented defaults, docs/config.md, recordings' TOML) matches
what the loader accepts, and every accepted value survives a write and a read."""

import dataclasses
import math
import subprocess
import sys
import typing
from pathlib import Path

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from errloop.core.runtime.config import (
    SessionConfig,
    config_fields,
    load_config,
    parse_config,
    to_toml,
)
from errloop.core.runtime.config_docs import commented_toml, render_markdown
from errloop.protocol.session import parse_config_dict

ROOT = Path(__file__).resolve().parents[2]


def test_every_key_has_help():
    missing = [f"{section}.{f.name}" for section, fields in config_fields() for f in fields
               if not f.metadata.get("help")]
    assert not missing


def test_defaults_printed_by_the_cli_load_back_as_the_defaults(tmp_path):
    out = subprocess.run([sys.executable, "-m", "errloop.cli", "config", "--defaults"],
                         capture_output=True, text=True, timeout=120, check=True)
    path = tmp_path / "defaults.toml"
    path.write_text(out.stdout)
    assert load_config(path).to_dict() == SessionConfig().to_dict()
    comments = [line for line in out.stdout.splitlines() if line.startswith("#")]
    assert "# Share of pre-programmed error moves [0 to 1]" in comments
    assert '# Feedback: visual, or visual+tactile [one of "V", "VT"]' in comments


def test_a_config_printed_in_full_loads_back_the_same():
    config = load_config(ROOT / "configs" / "sim.toml")
    again = parse_config(commented_toml(config))
    assert again.to_dict() == config.to_dict()


def test_config_docs_are_generated_from_the_dataclasses():
    docs = ROOT / "docs" / "config.md"
    assert docs.read_text(encoding="utf-8") == render_markdown()


# --------------------------------------------------------------------- round trip of values

_SPECIAL = {  # keys whose range the cross-checks narrow (odd lengths, reachable cells)
    ("training", "grid_length"): st.sampled_from([3, 5, 7]),
    ("testing", "grid_radius"): st.integers(1, 3),
    ("training", "orientations"): st.lists(st.sampled_from(["horizontal", "vertical"]),
                                           min_size=1, max_size=6),
    ("calibration", "delays_s"): st.lists(st.floats(allow_nan=False), min_size=1, max_size=5),
}


def _number(meta, integer):
    low, high = meta.get("min"), meta.get("max")
    if integer:
        return st.integers(int(low) if low is not None else -(2**63),
                           int(high) if high is not None else 2**63 - 1)
    return st.floats(low, high, allow_nan=False)  # infinite wherever a bound is open


def _strategy(section, f, tp):
    meta = f.metadata
    if (section, f.name) in _SPECIAL:
        return _SPECIAL[(section, f.name)]
    if meta.get("choices") is not None:
        return st.sampled_from(meta["choices"])
    if tp is bool:
        return st.booleans()
    if tp in (int, float):
        return _number(meta, tp is int)
    if tp is str:
        return st.text(max_size=30)
    if tp == list[str]:
        return st.lists(st.text(max_size=20), max_size=3)
    raise AssertionError(f"no strategy for {section}.{f.name}: {tp}")


def _config_data():
    defaults = SessionConfig().to_dict()
    sections = {}
    for section, fields in config_fields():
        if section == "robot":  # random task spaces are unreachable; keep the checked one
            sections[section] = st.just(defaults[section])
            continue
        hints = typing.get_type_hints(type(getattr(SessionConfig(), section)))
        sections[section] = st.fixed_dictionaries(
            {f.name: _strategy(section, f, hints[f.name]) for f in fields})
    return st.fixed_dictionaries(sections)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_config_data())
def test_every_accepted_config_round_trips_through_toml(data):
    assume(data["feedback"]["move_duration_s"] < data["training"]["inter_move_s"])
    assume(data["testing"]["trials"] or not data["calibration"]["model"])
    assume(data["testing"]["trials"] == 0
           or data["testing"]["route_trials"] <= data["testing"]["trials"])
    assert parse_config(to_toml(data)).to_dict() == data
    assert parse_config_dict(data, "rec").to_dict() == data  # a recording's config, resumed
    config = parse_config(to_toml(data))
    assert parse_config(commented_toml(config)).to_dict() == data


def test_infinity_and_nan_round_trip():
    data = SessionConfig().to_dict()
    data["faults"]["max_pause_s"] = math.inf
    data["learning"]["target_reward"] = -math.inf
    back = parse_config(to_toml(data))
    assert back.faults.max_pause_s == math.inf and back.learning.target_reward == -math.inf
    data["learning"]["target_reward"] = math.nan
    assert math.isnan(parse_config(to_toml(data)).learning.target_reward)
    assert dataclasses.asdict(back.robot) == data["robot"]
