"""`roomnav ...`: the one command-line entry point.

Every expected failure (bad config, missing device, corrupt file) ends as one line on stderr and
a non-zero exit code; a traceback means a bug in roomnav. Sub-command modules are imported
lazily so `roomnav diag lidar` on the robot never imports the simulator or torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from app.config import Config, ConfigError, load_config

EXIT_FAIL = 1  # a check or a mission failed
EXIT_USAGE = 2  # bad configuration or arguments


class CliError(Exception):
    """An error the user can fix; printed as one line."""


def _config(args: argparse.Namespace) -> Config:
    return load_config(getattr(args, "config", None))


def _setup_logs(cfg: Config, args: argparse.Namespace) -> None:
    from app.log import setup_logging

    level = "debug" if getattr(args, "verbose", False) else cfg.log.level
    # Diagnostics and benchmarks print tables on stdout; keep library chatter to warnings there.
    if getattr(args, "quiet_logs", False) and level == "info":
        level = "warning"
    setup_logging(level, cfg.log.format)


def _cmd_diag(args: argparse.Namespace) -> int:
    from app.diag import failed, render_json, render_table

    cfg = _config(args)
    _setup_logs(cfg, args)
    if args.device == "record-bundle":
        return _record_bundle(cfg, args)
    if args.device == "all":
        from app.diag.full import run_all

        try:
            checks = run_all(
                cfg,
                simulate=args.simulate,
                duration_s=args.duration,
                inject=args.inject,
                playback=args.playback,
            )
        except ValueError as exc:
            raise CliError(str(exc)) from None
        sys.stdout.write((render_json(checks) if args.json else render_table(checks)) + "\n")
        return EXIT_FAIL if failed(checks) else 0
    devices = ["lidar", "drives", "camera"] if args.device == "hal" else [args.device]
    checks = []
    for device in devices:
        module = importlib.import_module(f"app.diag.{device}")
        extra = {}
        if args.inject:
            valid = tuple(getattr(module, "INJECTIONS", ()))
            if not args.simulate or args.inject not in valid:
                names = ", ".join(valid) or "none"
                raise CliError(f"--inject for {device} needs --simulate and one of: {names}")
            extra["inject"] = args.inject
        checks += module.run(
            cfg, simulate=args.simulate, playback=args.playback, duration_s=args.duration, **extra
        )
    sys.stdout.write((render_json(checks) if args.json else render_table(checks)) + "\n")
    return EXIT_FAIL if failed(checks) else 0


def _record_bundle(cfg: Config, args: argparse.Namespace) -> int:
    from app.diag.bundle import record_bundle

    if args.out is None:
        raise CliError("record-bundle needs --out FILE.tar.gz")
    out = Path(args.out)
    log_file = Path(args.log) if args.log else None
    manifest = record_bundle(cfg, out, config_path=args.config, simulate=args.simulate, log_file=log_file)
    sys.stdout.write(f"wrote {out}: {len(manifest['files'])} files\n")
    for name, why in manifest["missing"].items():
        sys.stdout.write(f"  not included: {name}: {why}\n")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    cfg = _config(args)
    _setup_logs(cfg, args)
    module = importlib.import_module(f"app.bench.{args.target}")
    text: str = module.main(cfg, quick=args.quick)
    sys.stdout.write(text + "\n")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    cfg = _config(args)
    _setup_logs(cfg, args)
    if args.faults and args.hardware:
        raise CliError("--faults is for the simulated mission, not the --hardware demo")
    if args.hardware:
        from app import hal_demo

        return hal_demo.main(cfg, duration_s=args.duration, out_dir=Path(args.out))
    from app import demo
    from app.faults import FAULTS, FaultSpecError

    if args.faults == "list":
        for kind in FAULTS.values():
            sys.stdout.write(f"{kind.name:18s} at {kind.at_s:g} s for {kind.duration_s:g} s: {kind.what}\n")
        return 0
    # Without --config the demo uses its map's own site tuning.
    site_cfg = cfg if args.config is not None else None
    try:
        return demo.main(
            site_cfg, variant=args.variant, out_dir=Path(args.out), max_time_s=args.max_time,
            faults=args.faults,
        )
    except FaultSpecError as exc:
        raise CliError(f"--faults: {exc}") from None


def _cmd_config(args: argparse.Namespace) -> int:
    if args.action == "check":
        if args.file is None:
            raise CliError("config check needs a FILE")
        load_config(args.file)
        sys.stdout.write(f"{args.file}: OK\n")
        return 0
    from app.config import markdown_reference

    sys.stdout.write(markdown_reference() + "\n")
    return 0


# Modules that add their own sub-commands: each has ``register(subparsers)`` and sets ``func``.
COMMAND_MODULES: tuple[str, ...] = (
    "app.commands.record",
    "app.commands.map",
    "app.commands.roomnet",
    "app.commands.sim",
    "app.commands.service",
    "app.commands.fuzz",
    "app.commands.soak",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="roomnav", description="Image-goal navigation over a sparse room graph.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logs")
    sub = p.add_subparsers(dest="command", required=True)

    def with_config(sp: argparse.ArgumentParser) -> argparse.ArgumentParser:
        sp.add_argument("--config", type=Path, default=None, help="TOML configuration file")
        return sp

    d = with_config(sub.add_parser("diag", help="field diagnostics of the hardware"))
    d.add_argument("device", choices=["lidar", "drives", "camera", "hal", "all", "record-bundle"])
    d.add_argument("--simulate", action="store_true", help="run against the built-in device emulators")
    d.add_argument("--playback", default=None, help="camera: check a .bag/.db3 recording, not a live camera")
    d.add_argument("--duration", type=float, default=2.0, help="seconds to measure rates over")
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.add_argument("--inject", default=None, help="with --simulate: a fault to inject into the emulator")
    d.add_argument("--out", default=None, help="record-bundle: the .tar.gz to write")
    d.add_argument("--log", default=None, help="record-bundle: a log file to include (default: journalctl)")
    d.set_defaults(func=_cmd_diag, quiet_logs=True)

    b = with_config(sub.add_parser("bench", help="benchmarks (medians and p95 in this process)"))
    b.add_argument("target", choices=["hal", "sim", "perception", "safety", "control"])
    b.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    b.set_defaults(func=_cmd_bench, quiet_logs=True)

    m = with_config(sub.add_parser("demo", help="the image-goal mission in the simulated warehouse-4"))
    m.add_argument("--variant", default=None, help="a changed scene: moved, obstacles, covered, dim")
    m.add_argument("--max-time", type=float, default=600.0, help="simulated seconds before giving up")
    m.add_argument(
        "--hardware", action="store_true", help="the hardware-layer demo instead (drivers against emulators)"
    )
    m.add_argument("--duration", type=float, default=3.0, help="hardware demo: seconds")
    m.add_argument("--out", default="out/demo", help="folder for the demo's outputs")
    m.add_argument(
        "--faults", default=None, metavar="SPEC",
        help="inject faults: name[@t][:duration],... (t, duration in simulated s; 'list' lists them)",
    )
    m.set_defaults(func=_cmd_demo, quiet_logs=True)

    c = sub.add_parser("config", help="check a configuration file, or print the key reference")
    c.add_argument("action", choices=["check", "docs"])
    c.add_argument("file", nargs="?", type=Path)
    c.set_defaults(func=_cmd_config)

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from hal.types import HalError

    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except ConfigError as exc:
        sys.stderr.write(f"roomnav: configuration error: {exc}\n")
        return EXIT_USAGE
    except HalError as exc:
        sys.stderr.write(f"roomnav: {type(exc).__name__}: {exc}\n")
        return EXIT_FAIL
    except CliError as exc:
        sys.stderr.write(f"roomnav: {exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("roomnav: interrupted\n")
        return 130


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy: command modules raise app.cli.CliError,
    # which must be the class main() catches.
    from app.cli import main as _main

    sys.exit(_main())
