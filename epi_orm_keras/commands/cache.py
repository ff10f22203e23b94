"""``epi-orm-cache build``: build the offline patch cache ahead of training."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import cli, data_folder
from ..cache import build_cache
from ..cli import error_exit
from ..config import CacheSettings
from ..errors import EpiOrmError


def main(argv=None) -> int:
    """``epi-orm-cache build``: flags from :class:`CacheSettings`."""
    cli.plain_warnings()
    parser = argparse.ArgumentParser(prog="epi-orm-cache",
                                     description="Build the offline patch cache.")
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="build (or rebuild) a cache file")
    build.add_argument("--out", type=Path, default=Path("cache/hci.h5"),
                       help="cache file to write (default: cache/hci.h5)")
    cli.add_config_arguments(build, CacheSettings, "cache settings")
    args = parser.parse_args(argv)
    cli.check_config_arguments(build, args, CacheSettings)
    given = cli.given_values(args, CacheSettings)
    try:
        data_dir = data_folder.resolve_data_dir(given.pop("data_dir", None))
        settings = CacheSettings(data_dir=str(data_dir) if data_dir else None, **given)
        build_cache(args.out, settings)
    except (EpiOrmError, OSError) as exc:
        return error_exit(exc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
