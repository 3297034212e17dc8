"""The shipped systemd unit and lab configuration are consistent with the daemon."""

import configparser
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from aoctl.cli.main import build_parser
from aoctl.config import load_config

SYSTEMD = Path(__file__).parents[1] / "systemd"


def unit() -> configparser.ConfigParser:
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(SYSTEMD / "aoctl.service")
    return p


def test_unit_is_notify_with_watchdog_restart_and_hardening():
    s = unit()["Service"]
    assert s["Type"] == "notify" and int(s["WatchdogSec"]) > 0 and s["Restart"] == "on-failure"
    assert s["User"] == "aoctl" and s["ProtectSystem"] == "strict" and s["NoNewPrivileges"] == "yes"
    assert s["RestartPreventExitStatus"] == "2"  # bad config or state: exit code 2 of the CLI


def test_unit_command_line_parses_and_lab_config_validates():
    argv = shlex.split(unit()["Service"]["ExecStart"])
    args = build_parser().parse_args(argv[1:])
    assert args.command == "serve" and args.state_dir == "/var/lib/aoctl"
    lab = load_config(SYSTEMD / "config.lab.toml")
    assert lab.daemon.state_dir == "/var/lib/aoctl" and lab.calibration.lock_file.startswith("/run/aoctl/")
    assert lab.mirror.driver == "hv-serial"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_finds_nothing_but_the_missing_install():
    r = subprocess.run(["systemd-analyze", "verify", str(SYSTEMD / "aoctl.service")], capture_output=True, text=True)
    expected = ("is not executable", "No such file or directory")  # /opt/aoctl is not installed here
    problems = [x for x in (r.stdout + r.stderr).splitlines() if x.strip() and not any(e in x for e in expected)]
    assert not problems, problems
