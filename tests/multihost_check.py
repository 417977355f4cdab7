"""One of two processes of a multi-host run (see test_parallel.py): each has 4 forced
CPU devices, and `jmandril train --devices auto` spans all 8 of them."""

import sys

from jmandril import cli

if __name__ == "__main__":
    sys.exit(cli.main(sys.argv[1:]))
