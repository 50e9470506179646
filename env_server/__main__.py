"""``python -m env_server``: the env-server node of a kth run (see env_server/node.py)."""

import sys

from env_server.node import main

sys.exit(main())
