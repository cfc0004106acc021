"""The ``mocap`` command line: one subcommand per module in :mod:`server.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys

#: Subcommand name -> module under server.commands exposing add_parser() and run().
COMMANDS: dict[str, str] = {
    "serve": "ahrs_mocap.server.commands.serve",
    "simulate": "ahrs_mocap.server.commands.simulate",
    "fuse": "ahrs_mocap.server.commands.fuse",
    "magcal": "ahrs_mocap.server.commands.magcal",
    "bench": "ahrs_mocap.server.commands.bench",
    "export": "ahrs_mocap.server.commands.export",
    "scan": "ahrs_mocap.server.commands.scan",
    "reprocess": "ahrs_mocap.server.commands.reprocess",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocap",
        description="Browser-based motion capture for networks of wireless AHRS nodes.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMANDS.values():
        module = importlib.import_module(module_name)
        module.add_parser(sub)
    return parser


def _subcommand_parser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    """The parser of subcommand ``name`` (for its own usage line in errors)."""
    for action in parser._actions:  # argparse keeps subparsers only there
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:
            return action.choices[name]
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["serve"]:
        from ahrs_mocap.server.commands.serve import single_threaded_blas

        single_threaded_blas()  # before the parser's imports bring numpy in
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # `mocap serve --bogus` gets serve's usage, not the top-level one
        _subcommand_parser(parser, args.command).error(
            f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
