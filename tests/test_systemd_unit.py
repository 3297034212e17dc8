"""The shipped systemd unit and lab configuration are consistent with the daemon."""

import configparser
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from aoctl.cli.main import build_parser
from aoctl.config import load_config
from aoctl.core.errors import InputError
from aoctl.devices import simulated_roles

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


def filled_lab_config(tmp_path: Path) -> Path:
    """systemd/config.lab.toml with its placeholders filled in, as a lab would."""
    text = re.sub(r'"<fill in:[^"]*>"', '"/dev/ttyUSB0"', (SYSTEMD / "config.lab.toml").read_text())
    path = tmp_path / "config.toml"
    path.write_text(text)
    return path


def test_unit_command_line_parses_and_lab_config_validates(tmp_path):
    argv = shlex.split(unit()["Service"]["ExecStart"])
    args = build_parser().parse_args(argv[1:])
    assert args.command == "serve" and args.state_dir == "/var/lib/aoctl"
    lab = load_config(filled_lab_config(tmp_path))
    assert lab.daemon.state_dir == "/var/lib/aoctl"
    assert lab.mirror.driver == "hv-serial" and lab.mirror.options["watchdog_s"] > 2 * lab.mirror.options["timeout_s"]
    assert simulated_roles(lab) == ()  # every device real, the layout given
    assert lab.mirror.layout.n_electrodes == 49 and "layout" in lab.mirror.model_fields_set


def test_the_daemon_refuses_to_start_while_a_placeholder_is_left(tmp_path):
    with pytest.raises(InputError, match=r"fill in the placeholders first: mirror\.options\.port, wfs_camera"):
        load_config(SYSTEMD / "config.lab.toml")
    r = subprocess.run(
        [sys.executable, "-m", "aoctl", "serve", "--config", str(SYSTEMD / "config.lab.toml"),
         "--state-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "placeholders" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_real_mirror_beside_simulated_cameras_or_without_its_layout_is_refused(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[mirror]\ndriver = "hv-serial"\n')
    with pytest.raises(InputError, match="mixes real devices"):
        simulated_roles(load_config(path))
    path.write_text('allow_simulated_with_real = true\n[mirror]\ndriver = "hv-serial"\n')
    with pytest.raises(InputError, match=r"needs an explicit \[mirror.layout\]"):
        simulated_roles(load_config(path))
    path.write_text('allow_simulated_with_real = true\n[mirror]\ndriver = "hv-serial"\n[mirror.layout]\nsolid = 1\n')
    assert simulated_roles(load_config(path)) == ("wfs_camera", "focal_camera")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_finds_nothing_but_the_missing_install():
    r = subprocess.run(["systemd-analyze", "verify", str(SYSTEMD / "aoctl.service")], capture_output=True, text=True)
    expected = ("is not executable", "No such file or directory")  # /opt/aoctl is not installed here
    problems = [x for x in (r.stdout + r.stderr).splitlines() if x.strip() and not any(e in x for e in expected)]
    assert not problems, problems


def test_the_install_notes_put_the_units_documentation_where_it_points():
    from pathlib import Path

    root = Path(__file__).parents[1]
    doc = unit()["Unit"]["Documentation"].removeprefix("file://")
    assert doc.startswith("/opt/aoctl/docs/") and (root / "docs" / Path(doc).name).exists()
    assert "cp -r /path/to/aoctl/docs/. /opt/aoctl/docs/" in (root / "systemd" / "README.md").read_text()
