"""``python -m launch.run ...`` is ``kth run ...``."""

import sys

from launch.commands.run import standalone

sys.exit(standalone())
