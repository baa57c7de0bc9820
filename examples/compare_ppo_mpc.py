"""PPO vs MPC: collision rate against environment samples on both avoidance presets.

    python examples/compare_ppo_mpc.py [--full] [--out reports/compare]

The same as `gnn-agent compare`; --quick (the default) takes a few minutes.
"""

import sys

from gnn_agent.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", *sys.argv[1:]]))
