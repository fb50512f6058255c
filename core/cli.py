"""The ``pdlor`` console command. Each subcommand lives in its own module, imported only when
used, and exposes ``main(argv: list[str]) -> int``."""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "daemon": ("pdlor.daemon", "run the robot daemon (simulated hardware by default)"),
    "client": ("pdlor.client_cli", "talk to a running daemon: info | state | move ..."),
    "demo": ("pdlor.demo", "daemon + client on simulated hardware: move above the rack, print state, stop"),
    "sim": ("pdlor.sim_cli", "run one simulated device on its own: ur10 | ati"),
}


def _usage() -> str:
    lines = ["usage: pdlor <command> [options]", "", "commands:"]
    lines += [f"  {name:<8} {helptext}" for name, (_, helptext) in SUBCOMMANDS.items()]
    lines += ["", "pdlor <command> --help shows the options of one command.",
              "pdlor --version [-v] shows the version and which modules run compiled (-v: each one)."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    if args[0] in ("-V", "--version"):
        from pdlor import __version__, _native

        print(f"pdlor {__version__}: {_native.summary('-v' in args[1:] or '--verbose' in args[1:])}")
        return 0
    name = args[0]
    if name not in SUBCOMMANDS:
        print(f"pdlor: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(args[1:]) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
