"""Command-line interface: ``rvdjax <command>``."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rvdjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("config", help="print a scenario as TOML")
    p.add_argument("name", choices=["paper"], help="built-in scenario")
    args = parser.parse_args(argv)
    if args.command == "config":
        from rvdjax.config import Scenario

        sys.stdout.write(Scenario.paper().to_toml())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
