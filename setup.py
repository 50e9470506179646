"""The compiled learner step (agent_node._kernel), built by ``pip install -e .``.

Optional: where no C compiler is at hand the build goes on without it and the learner runs
its torch path (agent_node/kernel.py says which path is in use). Everything else is in
pyproject.toml.
"""

import sys

from setuptools import Extension, setup

# -ffp-contract=off: no multiply-add may be fused unless the source says fmaf (the kernel
# reproduces torch's rounding operation by operation); no -ffast-math for the same reason.
_FLAGS = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-fast-math", "-std=c11"]

setup(ext_modules=[Extension("agent_node._kernel", ["agent_node/_kernel.c"], extra_compile_args=_FLAGS,
                             depends=["agent_node/_kernel_body.h", "agent_node/_kernel_math.h", "agent_node/_kernel_avx512.h",
                                      "agent_node/_kernel_avx2.h", "agent_node/_kernel_mnt.h"], optional=True)])
