"""Train FP-DRL: `python run.py --env ant --num-envs 2048` (see --help)."""

import sys

from fpdrl_mjx.cli import main

if __name__ == "__main__":
    sys.exit(main())
