"""The command line of the scripts that print a report per file (`python scripts/<name>.py FILE ...`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def report_files(doc: str, report: Callable[[str], str]) -> None:
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", metavar="FILE")
    for path in parser.parse_args().files:
        print(report(path), flush=True)
