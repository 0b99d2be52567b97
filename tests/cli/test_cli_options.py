"""Flags every command shares, help on every argument, logging, `report` over mixed folders."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from errloop.cli.main import build_parser, leaf_parsers, main
from errloop.devices.lsl import lsl_log

ROOT = Path(__file__).resolve().parents[2]


def _commands() -> list[tuple[str, argparse.ArgumentParser]]:
    return [(p.prog, p) for p in leaf_parsers(build_parser())]


def test_every_argument_of_every_command_has_help():
    missing = [f"{prog} {a.option_strings or a.dest}" for prog, p in _commands()
               for a in p._actions if not a.help or a.help == argparse.SUPPRESS]
    assert missing == []
    assert len(_commands()) >= 11  # every subcommand, and both `cuffs` actions


@pytest.mark.parametrize("flags", [["-v"], ["-vv"], ["--log-level", "debug"], ["--quiet"],
                                   ["-q"], ["--debug"]])
def test_every_command_takes_the_common_flags(flags):
    for prog, parser in _commands():
        options = {s for a in parser._actions for s in a.option_strings}
        assert {"-v", "--verbose", "--log-level", "-q", "--quiet", "--debug"} <= options, prog
        positional = ["1"] * sum(1 for a in parser._actions if not a.option_strings
                                 and a.nargs in (None, "+"))
        required = [arg for a in parser._actions if a.required and a.option_strings
                    for arg in (a.option_strings[:1] if a.nargs == 0
                                else (a.option_strings[0], str(next(iter(a.choices or ["1"])))))]
        for group in parser._mutually_exclusive_groups:  # one of a required group, e.g. config
            first = group._group_actions[0]
            if group.required and first.option_strings:
                required += first.option_strings[:1] if first.nargs == 0 else [
                    first.option_strings[0], "1"]
        parser.parse_args([*positional, *required, *flags])


def test_whatever_is_written_takes_dash_o():
    writers = {"errloop run", "errloop report", "errloop study", "errloop calibrate",
               "errloop calibrate-overlay"}
    for prog, parser in _commands():
        if prog in writers:
            assert {"-o", "--output"} <= {s for a in parser._actions for s in a.option_strings}


def test_one_duration_flag_and_the_old_name_still_works():
    for prog, parser in _commands():
        options = {s for a in parser._actions for s in a.option_strings}
        assert "--run-for" not in options or "--seconds" in options, prog
    args = build_parser().parse_args(["robot-server", "--run-for", "2"])
    assert args.seconds == 2.0


def test_log_level_reaches_the_errloop_loggers(capsys):
    assert main(["devices", "--log-level", "info"]) == 0
    assert logging.getLogger("errloop.x").isEnabledFor(logging.INFO)
    assert main(["devices"]) == 0
    assert not logging.getLogger("errloop.x").isEnabledFor(logging.INFO)
    assert logging.getLogger("errloop.x").isEnabledFor(logging.WARNING)
    assert not logging.getLogger("pyxdf").isEnabledFor(logging.WARNING)  # libraries: from -v
    assert main(["devices", "-vv"]) == 0
    assert logging.getLogger("errloop.x").isEnabledFor(logging.DEBUG)
    assert logging.getLogger("pyxdf").isEnabledFor(logging.DEBUG)
    main(["devices"])


def test_liblsl_gets_the_users_config_with_a_log_level(tmp_path, monkeypatch):
    seen = []
    import pylsl

    monkeypatch.setattr(pylsl, "set_config_content", seen.append)
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text("[ports]\nIPv6 = disable\n")
    monkeypatch.setenv("LSLAPICFG", str(cfg))
    assert lsl_log.set_liblsl_log_level(verbose=False)
    assert seen[-1].startswith("[ports]\nIPv6 = disable\n") and "level = -2" in seen[-1]
    assert lsl_log.set_liblsl_log_level(verbose=True) and "level = 0" in seen[-1]
    cfg.write_text("[log]\nlevel = 4\n")  # the user's own setting wins
    assert not lsl_log.set_liblsl_log_level(verbose=False)


def test_liblsl_says_nothing_by_default_and_its_info_with_vv(tmp_path):
    code = ("import sys; from errloop.cli.main import configure_logging; import logging;"
            "configure_logging(int(sys.argv[1])); import pylsl, uuid;"
            "pylsl.StreamOutlet(pylsl.StreamInfo(uuid.uuid4().hex, 'EEG', 1, 100, "
            "'float32', uuid.uuid4().hex))")
    quiet = subprocess.run([sys.executable, "-c", code, str(logging.WARNING)],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
    loud = subprocess.run([sys.executable, "-c", code, str(logging.DEBUG)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert quiet.returncode == 0 and loud.returncode == 0, quiet.stderr + loud.stderr
    assert "INFO|" not in quiet.stderr
    assert "INFO|" in loud.stderr


def test_report_skips_folders_that_are_not_runs(tmp_path, capsys):
    only_config = tmp_path / "failed-start"
    only_config.mkdir()
    (only_config / "config.json").write_text("{}")
    assert main(["report", str(only_config), str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"errloop report: skipping {only_config}: no session.xdf (not a run folder)",
                   f"errloop report: skipping {tmp_path / 'absent'}: no session.xdf "
                   "(not a run folder)",
                   "errloop report: no run folder among the arguments"]


def test_run_into_a_log_writes_plain_progress_lines(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[session]\noutput_dir = "{tmp_path}"\n[training]\ntrials = 8\n'
                   '[testing]\ntrials = 0\n')
    r = subprocess.run([sys.executable, "-m", "errloop.cli", "run", str(cfg)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "INFO|" not in r.stderr
    progress = [line for line in r.stderr.splitlines() if line.startswith("run: ")]
    assert progress and progress[-1].startswith("run: training") and " 8/8 " in progress[-1]
    quiet = subprocess.run([sys.executable, "-m", "errloop.cli", "run", str(cfg), "-q"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
