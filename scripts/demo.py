#!/usr/bin/env python
"""The README's demo, kept for old instructions: the same as ``jaxcrack demo``.

Usage::

    python scripts/demo.py --out demo_out      # == jaxcrack demo --out demo_out

See ``jaxcrack demo --help`` for the options and README.md ("Command line and result files")
for what it writes.
"""

import sys

from jaxcrack.cli import main

if __name__ == "__main__":
    sys.exit(main(["demo", *sys.argv[1:]]))
