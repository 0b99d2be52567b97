import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def errloop(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_help_and_version():
    r = errloop("--help")
    assert r.returncode == 0 and "run" in r.stdout and "devices" in r.stdout
    assert errloop("--version").stdout.startswith("errloop ")


def test_usage_errors_exit_2():
    r = errloop("no-such-command")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    assert errloop().returncode == 2


def test_devices_lists_builtins():
    r = errloop("devices")
    assert r.returncode == 0
    assert "amplifier:" in r.stdout and "sim://" in r.stdout


def test_bad_config_exit_2_on_stderr_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[training]\ntrials = -1\n")
    r = errloop("run", str(bad))
    assert r.returncode == 2
    assert "bad.toml:2:" in r.stderr and "below the minimum" in r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    r = errloop("run", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "no such config file" in r.stderr


def test_bad_device_url_exit_2(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[devices]\namplifier = "nope://x"\n[training]\ntrials = 2\n')
    r = errloop("run", str(cfg), "--quiet")
    assert r.returncode == 2 and "'nope://x'" in r.stderr and "Traceback" not in r.stderr


def test_run_short_session(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[session]\noutput_dir = "{tmp_path}"\n[training]\ntrials = 8\n')
    r = errloop("run", str(cfg), "--quiet")
    assert r.returncode == 0, r.stderr
    run_dir = Path(r.stdout.strip().splitlines()[-1].removeprefix("results: "))
    assert (run_dir / "summary.json").exists()
