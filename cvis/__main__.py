"""``cvis`` (the console script) and ``python -m cvis``.

The command modules take a second or two to import (zenoh, pydantic, numpy): a Ctrl-C meanwhile exits 130 like
one during a command, without a traceback."""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from cvis.cli import main as cli_main
    except KeyboardInterrupt:
        return 130
    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
