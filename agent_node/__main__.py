"""``python -m agent_node``: one learner node of a kth run (see agent_node/node.py)."""

import sys

from agent_node.node import main

sys.exit(main())
