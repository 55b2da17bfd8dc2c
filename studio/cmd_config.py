"""``mocap config``: print the default run config, or check a config file and print it in full."""

from __future__ import annotations

import argparse

__all__ = ["cmd_config", "register"]


def cmd_config(args: argparse.Namespace) -> int:
    """Print the defaults (``--default``) or the resolved config of ``args.file``."""
    from studio.config import default_config_toml, load_config

    if args.default:
        print(default_config_toml(), end="")
        return 0
    cfg = load_config(args.file)
    print(f"# {args.file}: valid; every key, defaults filled in\n")
    print(cfg.to_toml(), end="")
    return 0


def register(sub) -> None:
    """Add ``mocap config`` to the subparsers of ``mocap``."""
    c = sub.add_parser("config", help="print the default run config, or check a run config file")
    what = c.add_mutually_exclusive_group(required=True)
    what.add_argument("--default", action="store_true", help="print the default run config as TOML")
    what.add_argument("file", nargs="?", help="run config (.toml) to check and print in full")
    c.set_defaults(func=cmd_config)
