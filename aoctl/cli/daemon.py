"""Daemon verbs: `aoctl serve` and the client verbs that talk to a running daemon.

aoctl serve [--config F] [--command-endpoint E] [--telemetry-endpoint E] [--frame-endpoint E] [--state-dir D]
aoctl status | aoctl loop start|stop|gain G | aoctl watch [TOPIC ...]
aoctl send CMD [KEY=VALUE ...] [--wait]      # any command of docs/daemon_protocol.md
aoctl history [--reference] | aoctl keys generate DIR --name NAME
aoctl bridge epics [--prefix AO:]            # an EPICS Channel Access IOC in front of the daemon
aoctl bridge tango [--device D] [--nodb --port P] [--allow-writes]   # a Tango device server
"""

from __future__ import annotations

import argparse
import json

from aoctl.core.errors import InputError

from .common import add_config_flag, say, with_flags


def _connection_flags(p: argparse.ArgumentParser) -> None:
    add_config_flag(p)
    p.add_argument("--command-endpoint", help="the daemon's command socket (default from [daemon])")
    p.add_argument("--telemetry-endpoint", help="the daemon's telemetry socket (default from [daemon])")
    p.add_argument("--frame-endpoint", help="the daemon's frame socket (default from [daemon])")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for an answer")


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "serve",
        help="run the daemon: devices, loop and calibration behind ZeroMQ commands and telemetry",
        description="Holds the devices of the configuration (the simulated bench by default), serves JSON "
        "commands on a ROUTER socket and telemetry on a PUB socket until SIGTERM, SIGINT or 'shutdown'.",
    )
    add_config_flag(p)
    p.add_argument("--command-endpoint", help="ROUTER endpoint (default tcp://127.0.0.1:5555)")
    p.add_argument("--telemetry-endpoint", help="PUB endpoint (default tcp://127.0.0.1:5556)")
    p.add_argument("--frame-endpoint", help="PUB endpoint for camera frames (default tcp://127.0.0.1:5557)")
    p.add_argument("--state-dir", help="reference, matrices and history (default ~/.local/state/aoctl)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])

    p = sub.add_parser("status", help="the running daemon's status (JSON)")
    _connection_flags(p)

    p = sub.add_parser("loop", help="start or stop the daemon's loop, or set its gain")
    p.add_argument("action", choices=["start", "stop", "gain"])
    p.add_argument("gain", nargs="?", type=float, help="for 'gain': the integrator gain (0..1]")
    p.add_argument("--leak", type=float, help="for 'gain': the integrator leak per step")
    _connection_flags(p)

    p = sub.add_parser("watch", help="print the daemon's telemetry, one readable line per message")
    p.add_argument("topics", nargs="*", help="loop, event, calibration, job, frame (default: all)")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--json", action="store_true", help="one JSON object per message (frames: shape, not pixels)")
    _connection_flags(p)

    p = sub.add_parser("send", help="send any command to the daemon and print the result (JSON)")
    p.add_argument("cmd", help="e.g. reference.get, interaction.measure, job.status")
    p.add_argument("arguments", nargs="*", metavar="KEY=VALUE", help="arguments; VALUE is JSON, else a string")
    p.add_argument("--wait", action="store_true", help="for jobs: wait for the job to end, show its progress")
    _connection_flags(p)

    p = sub.add_parser("history", help="the daemon's calibration runs (or reference changes)")
    p.add_argument("--reference", action="store_true", help="reference changes instead of calibration runs")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--json", action="store_true", help="the raw reply")
    _connection_flags(p)

    p = sub.add_parser("bridge", help="a facility control-system bridge to the running daemon (a process of its own)")
    systems = p.add_subparsers(dest="system", required=True, metavar="SYSTEM")
    e = systems.add_parser("epics", help="a Channel Access IOC (pip install 'aoctl[epics]')")
    e.add_argument("--prefix", help="PV name prefix (default [daemon.epics] prefix, AO:)")
    e.add_argument(
        "--interface",
        action="append",
        help="address to serve on, repeatable (default EPICS_CAS_INTF_ADDR_LIST, else [daemon.epics] "
        "interfaces: loopback)",
    )
    _connection_flags(e)
    t = systems.add_parser("tango", help="a Tango device server (pip install 'aoctl[tango]')")
    t.add_argument("--device", help="the device name (default [daemon.tango] device, aoctl/ao/1)")
    t.add_argument(
        "--allow-writes",
        action="store_true",
        help="accept the commands and writes that move the mirror (off by default: Tango has no login)",
    )
    t.add_argument("--nodb", action="store_true", help="run without a Tango database (needs --port)")
    t.add_argument("--port", type=int, help="the server's TCP port")
    _connection_flags(t)

    p = sub.add_parser("keys", help="CURVE key pairs for the daemon and its clients")
    p.add_argument("action", choices=["generate"])
    p.add_argument("folder", help="where NAME.key and NAME.key_secret are written")
    p.add_argument("--name", required=True, help="e.g. the host name of the daemon or of a client")


def with_endpoints(config, args: argparse.Namespace):
    """config with [daemon] endpoints and state directory overridden by the flags given."""
    daemon = with_flags(config.daemon, args, ("command_endpoint", "telemetry_endpoint", "frame_endpoint", "state_dir"))
    return config.model_copy(update={"daemon": daemon})


def client(config, timeout_s: float = 10.0):
    from aoctl.daemon.client import DaemonClient

    return DaemonClient(config.daemon, timeout_s=timeout_s)


def cmd_serve(args: argparse.Namespace, config) -> int:
    import logging

    from aoctl.daemon.serve import serve, setup_logging

    setup_logging(getattr(logging, args.log_level.upper()))
    config = with_endpoints(config, args)
    web = None
    if config.daemon.web.enabled:  # before the daemon opens the devices: a bad host or a busy port is exit 2
        from aoctl.bridge.web import WebView

        web = WebView(config.daemon, config.calibration.run_root, config.calibration.pixel_scale,
                      config.mirror.layout, config.mirror.safety)  # fmt: skip
        web.start()
    try:
        return serve(config)
    finally:
        if web is not None:
            web.close()


def _print(doc) -> None:
    print(json.dumps(doc, indent=2))


def cmd_client(args: argparse.Namespace, config) -> int:
    config = with_endpoints(config, args)
    if args.command == "bridge":
        return cmd_bridge(args, config)
    if args.command == "watch":
        from aoctl.daemon.client import subscribe

        from .readable import for_json, telemetry_line

        for n, (topic, message) in enumerate(subscribe(config.daemon, args.topics or [""]), 1):
            print(json.dumps(for_json(message)) if args.json else telemetry_line(topic, message), flush=True)
            if args.count is not None and n >= args.count:
                break
        return 0
    with client(config, args.timeout) as c:
        if args.command == "status":
            _print(c.request("status"))
        elif args.command == "loop":
            if args.action == "gain":
                if args.gain is None:
                    raise InputError("aoctl loop gain G: give the gain")
                _print(c.request("loop.gain", gain=args.gain, **({} if args.leak is None else {"leak": args.leak})))
            else:
                _print(c.request(f"loop.{args.action}"))
        elif args.command == "history":
            from .readable import history_table

            cmd = "reference.history" if args.reference else "calibration.history"
            result = c.request(cmd, limit=args.limit)
            print(json.dumps(result, indent=2) if args.json else history_table(result, args.reference))
        elif args.command == "send":
            if args.cmd == "control.take" and not config.daemon.client_secret_key:
                raise InputError(
                    "control.take from the command line would hold control for a connection that closes at once "
                    "(and lock everyone out for control_lease_s): take it from a client that stays connected, "
                    "or with CURVE keys, where control follows the key"
                )
            result = c.request(args.cmd, **_arguments(args.arguments))
            if args.wait and isinstance(result, dict) and "job" in result and result.get("state") == "running":
                result = c.wait_job(result["job"], on_progress=lambda e: say(json.dumps(e)))
            _print(result)
    return 0


def _arguments(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"argument {item!r}: use KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def cmd_keys(args: argparse.Namespace) -> int:
    from aoctl.daemon.security import generate_keys

    public, secret = generate_keys(args.folder, args.name)
    say(f"wrote {public} (public: give it to the other side) and {secret} (secret: keep it, mode 600)")
    return 0


def calibrate_via_daemon(args: argparse.Namespace, config, settings) -> int:
    """`aoctl calibrate --daemon`: the same run as a job of the running daemon, with the same output."""
    from aoctl.control.calibration_result import CalibrationResult, IterationResult

    from .calibration_output import print_result, show_iteration

    arguments = {k: getattr(args, k) for k in ("iterations", "modes", "gain") if getattr(args, k) is not None}
    with client(config) as c:
        job = c.request("calibrate", **arguments)
        say(f"calibration job {job['job']} on the daemon at {c.endpoint}")
        info = c.wait_job(job["job"], on_progress=lambda e: show_iteration(IterationResult.model_validate(e)))
    if info["state"] != "done":
        err = info.get("error") or {}
        raise InputError(f"calibration job {info['job']} {info['state']}: {err.get('message', '')}")
    doc = dict(info["result"])
    plots = doc.pop("plots", [])
    result = CalibrationResult.model_validate(doc)
    print_result(result, plots, args.json, (info["finished"] or 0) - info["started"])
    return 0


def cmd_bridge(args: argparse.Namespace, config) -> int:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.system == "tango":
        return _tango(args, config)
    try:
        from aoctl.bridge.epics import serve_ioc
    except ImportError as e:
        raise InputError(f"the EPICS bridge needs caproto: pip install 'aoctl[epics]' ({e})") from None
    return serve_ioc(config.daemon, args.prefix, args.interface)


def _tango(args: argparse.Namespace, config) -> int:
    if args.nodb and args.port is None:
        raise InputError("--nodb needs --port: without a database, clients find the device by host and port")
    try:
        from aoctl.bridge.tango import serve_tango
    except ImportError as e:
        raise InputError(f"the Tango bridge needs pytango: pip install 'aoctl[tango]' ({e})") from None
    settings = config.daemon.tango
    device = args.device or settings.device
    from aoctl.daemon.settings import TangoSettings

    try:
        TangoSettings(device=device)
    except ValueError:
        raise InputError(f"--device {device!r}: a Tango device name is domain/family/member") from None
    return serve_tango(config.daemon, device, args.allow_writes or settings.allow_writes, args.nodb, args.port)
