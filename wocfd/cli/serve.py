"""``wocfd serve`` and ``wocfd check-config``: the daemon's command-line front door."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import errno
import logging
import shutil
import signal
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..config import DEFAULT_PATH, Config, check_config, load_config
from ..errors import ConfigError, StoreError
from ..logs import setup_logging

log = logging.getLogger("wocfd.serve")

EX_CONFIG = 78  # sysexits.h: configuration error (the unit does not restart on it)


def register(subparsers) -> None:
    serve = subparsers.add_parser(
        "serve", help="run the daemon: command port, calibrations, result store",
        description="Run the wocfd daemon in the foreground (systemd Type=notify).")
    source = serve.add_mutually_exclusive_group()
    source.add_argument("--config", metavar="FILE",
                        help=f"configuration file (default: {DEFAULT_PATH})")
    source.add_argument("--sim", action="store_true",
                        help="a self-contained simulated cell (robot and camera are the sim "
                             "plugins; the scene's work object is work object 1)")
    serve.add_argument("--scene", metavar="FILE",
                       help="scene file for --sim (default: the bundled default scene)")
    serve.add_argument("--port", type=int, metavar="N",
                       help="command port (overrides the config; 0 = any free port)")
    serve.add_argument("--bind", metavar="ADDR",
                       help="address to listen on (overrides the config)")
    serve.add_argument("--state-dir", metavar="DIR",
                       help="state directory (overrides the config; --sim: default a "
                            "temporary directory removed at exit)")
    serve.add_argument("--web-port", type=int, metavar="N",
                       help="port of the web page and HTTP API (overrides the config's web.port; "
                            "0 = any free port)")
    serve.add_argument("--web-token", metavar="T",
                       help="token that enables the web page's actions (overrides web.token)")
    serve.add_argument("--no-web", action="store_true", help="serve no web page")
    serve.add_argument("--modbus-port", type=int, metavar="N",
                       help="serve the Modbus/TCP face for PLCs on port N (docs/plc.md; "
                            "overrides plc.port, turns the face on; 0 = any free port)")
    serve.add_argument("--opcua-port", type=int, metavar="N",
                       help="serve the OPC UA face on port N (docs/opcua.md; overrides "
                            "opcua.port, turns the face on; with --sim the user sim/sim may "
                            "call methods)")
    serve.set_defaults(func=run_serve)

    check = subparsers.add_parser(
        "check-config", help="validate a configuration file and list every error",
        description="Validate a configuration file; exit 0 when it is valid, 78 when not.")
    check.add_argument("file", nargs="?", default=DEFAULT_PATH, metavar="FILE")
    check.set_defaults(func=run_check_config)


def run_check_config(args: argparse.Namespace) -> int:
    errors = check_config(args.file)
    for err in errors:
        print(f"{err.file}: {err.key}: {err.reason}", file=sys.stderr)
    if errors:
        print(f"{args.file}: {len(errors)} error{'s' if len(errors) != 1 else ''}",
              file=sys.stderr)
        return EX_CONFIG
    config = load_config(args.file)
    print(f"{args.file}: OK (robot {config.robot.get('driver')}, camera "
          f"{config.camera.get('driver')}, {len(config.work_objects)} work object"
          f"{'s' if len(config.work_objects) != 1 else ''}, port {config.server.bind}:"
          f"{config.server.port})")
    return 0


def sim_config(scene_path: str | None, state_dir: Path) -> Config:
    """A config for a simulated cell: robot and camera are the sim plugins on one world made
    from the scene (in the device worker); the scene's work object is work object 1, its
    search pose the scene's start pose."""
    from ..sim.scene import default_scene, load_scene
    scene = load_scene(scene_path) if scene_path else default_scene()
    block = {"driver": "sim", "world": "serve"}
    if scene_path:
        block["scene"] = str(Path(scene.source).resolve())   # the worker's directory may differ
    # The taught search pose of a real cell: every run starts there (as a cell program brings
    # the robot home first), not wherever the last run's camera check left it.
    spec = dataclasses.replace(scene.work_object_spec(id=1),
                               search_pose=np.array(scene.robot.start))
    return Config(source=f"--sim {scene_path or '(default scene)'}", robot=dict(block),
                  camera=dict(block), work_objects={spec.id: spec}, state_dir=state_dir)


def face_overrides(cfg: Config, args: argparse.Namespace) -> Config:
    """``--modbus-port`` and ``--opcua-port``: the face on, on that port."""
    from ..faces import OpcUaConfig, PlcConfig
    if getattr(args, "modbus_port", None) is not None:
        cfg = cfg.replace(plc=dataclasses.replace(cfg.plc or PlcConfig(), port=args.modbus_port))
    if getattr(args, "opcua_port", None) is not None:
        opcua = dataclasses.replace(cfg.opcua or OpcUaConfig(), port=args.opcua_port)
        if args.sim and not opcua.users:
            from ..faces import SIM_OPCUA_USERS
            opcua = dataclasses.replace(opcua, users=dict(SIM_OPCUA_USERS))
        cfg = cfg.replace(opcua=opcua)
    return cfg


def run_serve(args: argparse.Namespace) -> int:
    # A reload asked for while starting must not kill the daemon (SIGHUP's default action);
    # the event loop installs the real handler once it runs.
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    cli_level = getattr(args, "log_level", None)
    setup_logging(cli_level or "info")
    if args.scene and not args.sim:
        print("wocfd serve: --scene needs --sim", file=sys.stderr)
        return 2
    temp_dir = None
    config_path = None
    try:
        if args.sim:
            if args.state_dir:
                state_dir = Path(args.state_dir).resolve()
            else:
                temp_dir = tempfile.mkdtemp(prefix="wocfd-sim-")
                state_dir = Path(temp_dir)
            config = sim_config(args.scene, state_dir)
        else:
            config_path = args.config or DEFAULT_PATH
            errors = check_config(config_path)
            if errors:
                for err in errors:
                    log.error("%s", err)
                log.error("%s: %d error(s); not starting", config_path, len(errors))
                return EX_CONFIG
            config = load_config(config_path)

        def overrides(cfg: Config) -> Config:
            server = dataclasses.replace(
                cfg.server, bind=args.bind if args.bind is not None else cfg.server.bind,
                port=args.port if args.port is not None else cfg.server.port)
            if args.state_dir:
                cfg = cfg.replace(state_dir=Path(args.state_dir).resolve())
            web = cfg.web
            if args.web_port is not None or args.web_token is not None or args.no_web:
                web = dataclasses.replace(
                    web, port=web.port if args.web_port is None else args.web_port,
                    token=web.token if args.web_token is None else args.web_token,
                    enabled=web.enabled and not args.no_web)
                if web.problem():
                    raise ValueError(f"web: {web.problem()}")
            return face_overrides(cfg.replace(server=server, web=web), args)

        try:
            config = overrides(config)
        except ValueError as err:
            log.error("command line: %s", err)
            return 2
        if cli_level is None:
            logging.getLogger().setLevel(config.log_level.upper())
        from ..daemon import Daemon
        daemon = Daemon(config, config_path=config_path, cli_log_level=cli_level,
                        overrides=overrides)
        return asyncio.run(daemon.run())
    except ConfigError as err:
        log.error("%s", err)
        return EX_CONFIG
    except StoreError as err:
        log.error("%s", err)
        return 1
    except OSError as err:  # e.g. the port is taken
        if err.errno == errno.EADDRINUSE:
            log.error("cannot start: %s: another program (another wocfd?) listens on that "
                      "port; stop it, or choose a free one with --port N (or server.port in "
                      "the config)", err)
        else:
            log.error("cannot start: %s", err)
        return 1
    finally:
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)
