"""``python -m nvbm.distributed ROLE ...``: a node (``play``, ``frontend``, ``backend``, ``station``)
or ``up`` in a process of its own, without the rest of the CLI -- what ``nvbm up``, the netns
script and the tests spawn.

The commands live in :mod:`nvbm.nodes` (the nodes and this entry point), :mod:`nvbm.up` (``nvbm
up``), :mod:`nvbm.scheduling` (priorities) and :mod:`nvbm.flags` (flag checks); their argparse
subcommands in :mod:`nvbm.cli`.
"""

from __future__ import annotations

import sys

from nvbm.nodes import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
