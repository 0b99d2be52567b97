"""``errloop rehearse``: the shipped lab configs parse and rehearse (with faults, in virtual
time, through their own drivers); bad faults, and faults the config has no device for, are
one line, exit 2, before anything starts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rehearsal_support import (
    ROOT,
    assert_complete,
    lost_then_ok,
    paused_and_resumed_after,
    quick_lab_config,
)

from errloop.core.runtime.config import load_config
from errloop.devices.registry import resolve

pytestmark = pytest.mark.timeout(300)
TRIALS = 16


def errloop(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], cwd=cwd,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=280)


@pytest.mark.parametrize("lab", ["udp", "rtde"])
def test_the_lab_configs_name_hardware_only_and_every_url_resolves(lab):
    config = load_config(ROOT / "configs" / f"lab-{lab}.toml")
    urls = {k: v for k, v in vars(config.devices).items() if v}
    assert "amplifier" in urls and "manipulator" in urls and "vibrotactile" in urls
    for kind, url in urls.items():
        assert not url.startswith("sim://"), url
        resolve(kind, url)  # a registered driver, and a well-formed URL


@pytest.mark.parametrize(("spec", "says"), [
    ("robot-stall@soon", "'robot-stall@soon': the time 'soon'"),
    ("wobble@3s", "unknown fault 'wobble'"),
    ("udp-loss:200%", "'udp-loss:200%'"),
])
def test_a_bad_faults_spec_is_one_line_and_exit_2(tmp_path, spec, says):
    config = quick_lab_config("udp", tmp_path)
    r = errloop("rehearse", str(config), "--realtime", "--faults", spec, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("errloop rehearse: --faults"), r.stderr
    assert says in lines[0]
    assert not (tmp_path / "runs").exists()  # refused before anything started


def test_a_fault_the_config_has_no_device_for_is_refused(tmp_path):
    config = quick_lab_config("rtde", tmp_path)
    r = errloop("rehearse", str(config), "--realtime", "--faults", "udp-loss:10%",
                cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "needs a ur5+udp:// manipulator" in r.stderr and len(r.stderr.splitlines()) == 1


def test_virtual_time_drives_the_lab_rtde_lsl_and_can_drivers_in_memory_through_faults(
        tmp_path):
    config = quick_lab_config("rtde", tmp_path)
    out = tmp_path / "run"
    r = errloop("rehearse", str(config), "--trials", str(TRIALS), "-o", str(out), "-q",
                "--faults", "cuffs-unplug@6s:2s,lsl-restart@12s:1s,robot-stall@18s:0.8s",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rehearsal"]["clock"] == "virtual"
    lab = summary["rehearsal"]["lab_devices"]
    assert lab["manipulator"] == "ur5+rtde://192.168.1.20"
    # the lab's own ur5+rtde://, lsl:// and can:// drivers, URLs as written, against the
    # in-memory lab (the simulated UR controller at 192.168.1.20:30004 and :29999)
    for kind, scheme in (("manipulator", "ur5+rtde://"), ("amplifier", "lsl://"),
                         ("vibrotactile", "can://")):
        assert summary["devices"][kind] == lab[kind]
        assert summary["devices"][kind].startswith(scheme)
    # the RTDE client's figures: one reconnect, after the stall; the other gap is the
    # program's watchdog, tripped before the driver's first heartbeat (the controller
    # plays from the session's first use of the network; the amplifier opens first)
    arm = summary["links"]["ur5-rtde"]
    assert arm["rtde_reconnects"] == 1 and arm["gaps"] == arm["reconnects"] == 2, arm
    eeg = summary["links"]["lsl:gUSBamp"]
    assert eeg["gaps"] == eeg["reconnects"] == 1 and eeg["clock_offsets"] >= 2
    folds = summary["rehearsal"]["calibration_folds"]
    assert folds["used"] == min(folds["configured"], folds["errors"],
                                folds["trials"] - folds["errors"])
    if folds["used"] < folds["configured"]:
        assert f"{folds['used']}-fold cross-validation instead of 10" in r.stdout
    # each fault at exactly its session time: the CAN node gone, the EEG outlet gone and
    # published again, the UR controller frozen; each time the session paused and went on
    assert summary["rehearsal"]["faults"] == [
        {"fault": "cuffs-unplug@6s:2s", "started_s": 6.0, "ended_s": 8.0},
        {"fault": "lsl-restart@12s:1s", "started_s": 12.0, "ended_s": 13.0},
        {"fault": "robot-stall@18s:0.8s", "started_s": 18.0, "ended_s": 18.8}]
    assert "fault cuffs-unplug@6s:2s at 6.0 s" in r.stdout
    events = assert_complete(out, TRIALS)
    start = next(e["t"] for e in events if e["type"] == "PhaseChanged"
                 and e["phase"] == "training")
    assert lost_then_ok(events, "cuffs:", start + 6.0)[0] != "ok"
    paused_and_resumed_after(events, start + 6.0)
    assert lost_then_ok(events, "lsl:", start + 12.0)[0] == "stream_lost"
    paused_and_resumed_after(events, start + 12.0)
    assert lost_then_ok(events, "ur5-rtde", start + 18.0) == (
        "link_lost", "reconnected, recipes sent again (1)")
    paused_and_resumed_after(events, start + 18.0)


def test_virtual_time_drives_the_lab_udp_and_serial_drivers_in_memory_through_loss(
        tmp_path):
    config = quick_lab_config("udp", tmp_path)
    text = config.read_text()
    lab = {line.split("=", 1)[0].strip(): line.split("=", 1)[1].strip().strip('"')
           for line in text.splitlines() if line.startswith(("manipulator", "vibrotactile"))}
    out = tmp_path / "run"
    r = errloop("rehearse", str(config), "--trials", str(TRIALS), "-o", str(out), "-q",
                "--faults", "udp-loss:10%", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    # the lab's own URLs, as written: their real drivers ran, against the in-memory lab
    assert summary["devices"]["manipulator"] == lab["manipulator"]
    assert summary["devices"]["vibrotactile"] == lab["vibrotactile"]
    assert summary["devices"]["amplifier"] == "lsl://?name=gUSBamp&type=EEG"
    assert summary["links"]["lsl:gUSBamp"]["clock_offsets"] >= 2
    # over a network that drops a tenth of the datagrams, which retransmits make up for
    [loss] = summary["rehearsal"]["faults"]
    assert loss["fault"] == "udp-loss:10%" and loss["dropped"] > 0
    assert f"fault udp-loss:10%: {loss['dropped']} datagrams dropped" in r.stdout
    udp = summary["links"]["ur5-udp"]
    assert udp["retransmits"] > 0 and udp["round_trip_ms"]["n"] >= 2 * TRIALS
    events = assert_complete(out, TRIALS)
    assert [e for e in events if e["type"] == "VibrationStarted"]


def test_too_few_trials_to_calibrate_is_one_line_naming_the_way_out(tmp_path):
    config = quick_lab_config("rtde", tmp_path)
    r = errloop("rehearse", str(config), "--trials", "2", "-q", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert "calibration needs" in r.stderr and "more --trials" in r.stderr
    r = errloop("rehearse", str(config), "--trials", "0", cwd=tmp_path)
    assert r.returncode == 2 and "--trials 0" in r.stderr, r.stderr
