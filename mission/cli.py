"""The `coneguard` command line: one sub-command per module, imported only when used.

Each sub-command lives in the module that owns it and exposes two functions:

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int        # the process exit code

Library code raises; only this module turns errors into messages and exit codes.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

# sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("mission.demo", "fly the embedded demo mission on the built-in emulator"),
    "run": ("mission.run", "fly a mission file against external or emulated vehicles"),
    "check": ("mission.check", "validate a mission or case file before anything arms"),
    "simulate": ("mission.simulate", "run a case study in the fast closed-loop simulator (no MAVLink)"),
    "sitl": ("sitl.cli", "run the MAVLink vehicle emulator"),
    "plot": ("mission.plots", "draw the paper-style plots of a run directory"),
    "log": ("mission.binlog", "export or check the binary flight logs (flight.bin) of a run directory"),
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="coneguard", description="coneguard: safe tracking among moving obstacles")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    wanted = argv[0] if argv else None
    for name, (module_name, help_text) in COMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        sub_parser.set_defaults(_module=module_name)
        if name == wanted:
            importlib.import_module(module_name).add_arguments(sub_parser)
    args = parser.parse_args(argv)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("coneguard: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, TimeoutError) as exc:  # ConfigError, LinkError, LinkTimeout derive from these
        print(f"coneguard {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
