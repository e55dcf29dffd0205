"""The ``policies`` command line (control policies)."""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from pendata import __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``policies``."""
    parser = argparse.ArgumentParser(prog="policies", description=__doc__)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.parse_args(argv)
    parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
