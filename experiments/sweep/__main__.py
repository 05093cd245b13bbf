"""`python -m experiments.sweep [flags]`: see `experiments.sweep` (the flags: `--help`)."""

import sys

from experiments.sweep.cli import main

if __name__ == "__main__":  # a spawned worker process imports this module too; only the sweep runs main
    sys.exit(main())
