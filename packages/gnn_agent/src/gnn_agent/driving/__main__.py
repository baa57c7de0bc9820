"""``python -m gnn_agent.driving``: the driving comparison (gnn_agent.driving.report)."""

import sys

from .report import main

sys.exit(main())
