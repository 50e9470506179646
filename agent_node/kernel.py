"""Which learner step runs: the compiled kernel (``agent_node._kernel``) or the torch path of qnet_torch.py.

The kernel does a learner's whole SGD step in one C call per engine or node step (gather its minibatch from
the buffer, target forward, online forward, loss, backward, SGD, target copy) over the learning rows only, and
the one-row forwards of decide/answer. The step around it is compiled too, one call each per step over every
row: ``act`` (forward, epsilon-greedy with its keyed draws, M and h), ``store`` (the replay writes), ``learn``
(which rows learn, their minibatch indices, tau, the target sync and the updates), ``learn_online`` (the same
for Eq. 21's one-transition updates), ``uniforms`` (an episode's table of keyed draws), and the environment's
``mnt_step`` and ``mnt_observe`` (env_server/mnt_core.py; the observation and both masks). The numpy version of
each stays beside it (learner.py, replay.py, protocol/keyed_random.py, mnt_core.py): the torch path runs it, and
``use("c-update")`` runs it around the kernel's update, the oracle the tests compare the compiled step against
bit for bit. Of the transfer rules' own work, the KT rule's answers to advice queries (``kt_answer``) and their
adoption (``kt_adopt``, eTL's mutation with it) are compiled, and the sweep engine's stores of the experiences
its rows share with their seed's other rows (``store_peers``); the sharing decisions stay numpy (Eq. 13's exp
is numpy's float64 one). The kernel reproduces the torch path bit for bit by computing every sum in the order
torch, MKL and numpy compute it on the reference machine (an AVX-512 x86-64 CPU, torch 2.13 CPU, numpy 2.x),
found by probing:

- K = 32 products (``torch.bmm``/``baddbmm`` on 32 samples, MKL's batched gemm): one
  sequential fma per contraction index from +0, the bias added last.
- One-row products of at least 400 multiply-adds (MKL): a blocked order for the first 32 output
  columns and a plain fma chain from the bias for the rest (``_kernel_body.h``
  ``layer1_hidden``); the transposed 36 x 36 backward product a 16-lane order
  (``back1_hidden``). Under 400 multiply-adds torch's own loop: unfused, from 0, bias last.
- ``torch.sum`` over 32 samples: rows 0-15 plus rows 16-31 for the vectorised columns (0-31
  of 36, 0-3 of 5), four interleaved partial sums added left to right for the others.
- numpy's float32 ``exp``: its AVX512F/AVX2 Cody-Waite + P5/Q2 routine (checked equal over all
  2**32 float32 inputs); the elementwise steps in the order qnet_torch.py writes them.

The kernel uses IEEE operations and fused multiply-adds only and is compiled with
``-ffp-contract=off``, so its bits are the same on every CPU and for each of its builds (AVX-512 and
AVX2+FMA, their K = 32 loops written with intrinsics, the same operations per element; baseline x86-64,
which has no FMA instruction: each multiply-add exact in double lanes with the sum rounded to odd,
``kth_fma_exact``, ~0.02 of the AVX2 build's speed; ``_kernel.fma`` runs the build's multiply-add).
Whether torch's are the same depends on the CPU: hence the choice below.

``KTH_KERNEL`` (environment, read at import) picks the path: ``auto`` (default) the kernel when
it is built, else torch; ``c`` the kernel (an error if it is not built); ``c-avx512``, ``c-avx2`` or
``c-generic`` the kernel on that build (an error if the CPU cannot run it; the same bits: for a host
where ``kth bench sweep --builds`` finds another build faster than the widest); ``torch`` the torch path.
``auto`` prefers the kernel on every CPU because its bits are the same on every CPU: they are
the reference machine's torch bits, so published results re-compute exactly wherever the kernel
builds. The torch path's bits depend on the CPU (MKL picks its summation orders by CPU: on an AMD
EPYC with AVX-512 they differ from the reference machine's after one learning step);
tests/test_kernel.py compares the paths bit for bit where torch's orders are the kernel's, else to rounding.
The kernel serves learners of 36 hidden units and minibatches of 32 (the orders were probed for
those shapes); others take the torch path. :data:`PATH` says what is in use; every result's
``versions`` records it.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator

_CHOICES = ("auto", "c", "torch")
#: The kernel's builds, widest first (``KTH_KERNEL=c-<build>`` names one).
BUILDS = ("avx512", "avx2", "generic")
#: The kernel's entry points' version (``KTH_ABI`` of _kernel.c): a build of another one is refused.
ABI = 4


def stale(kernel) -> str | None:
    """Why a built kernel module does not serve this tree (its entry points' version differs), else None."""
    built = getattr(kernel, "ABI", None)
    if built == ABI:
        return None
    return (f"agent_node._kernel is a stale build (entry points version {built}, this tree needs {ABI}): "
            "rebuild it with pip install -e . (or python setup.py build_ext --inplace)")


def _runnable(widest: str) -> list[str]:
    """The builds a CPU whose widest build is ``widest`` runs, widest first."""
    return list(BUILDS[BUILDS.index(widest):])


def _choose() -> tuple[object | None, str | None, str]:
    """(kernel module or None, the build its calls run or None, description of the path in use); a build named
    by ``KTH_KERNEL=c-<build>`` is made the one the kernel's calls run."""
    want = os.environ.get("KTH_KERNEL", "auto")
    named = want[2:] if want.startswith("c-") and want[2:] in BUILDS else None
    if want not in _CHOICES and named is None:
        every = ", ".join(_CHOICES + tuple(f"c-{b}" for b in BUILDS))
        print(f"kth: KTH_KERNEL must be one of {every}, got {want!r}", file=sys.stderr)
        raise SystemExit(2)
    if want == "torch":
        return None, None, "torch (KTH_KERNEL=torch)"
    try:
        from agent_node import _kernel
    except ImportError:
        if want != "auto":
            print(f"kth: KTH_KERNEL={want} but agent_node._kernel is not built (pip install -e . with a C compiler)",
                  file=sys.stderr)
            raise SystemExit(2)
        return None, None, "torch (agent_node._kernel not built)"
    if (why := stale(_kernel)) is not None:
        print(f"kth: {why}", file=sys.stderr)
        raise SystemExit(2)
    if named is not None:
        if named not in _runnable(_kernel.BEST_ISA):
            print(f"kth: KTH_KERNEL={want}: this CPU runs the builds {', '.join(_runnable(_kernel.BEST_ISA))}",
                  file=sys.stderr)
            raise SystemExit(2)
        _kernel.use_isa(named)
    chosen = named or _kernel.BEST_ISA
    name = f"c-{chosen} (hidden {_kernel.HIDDEN}, minibatch {_kernel.BATCH}; other shapes torch)"
    return _kernel, chosen, name + (f" (KTH_KERNEL={want})" if want != "auto" else "")


#: The kernel module or None; the build its calls run (of :func:`builds`: ``KTH_KERNEL=c-<build>`` or the
#: widest) or None; the path's description.
KERNEL, CHOSEN_BUILD, PATH = _choose()
_active = KERNEL
_step = True  # learners take the compiled step around the update too (not only the update)


def for_shape(hidden: int, batch_size: int, obs_dim: int):
    """The kernel module when learners of this shape, made now, take the compiled path, else None.

    (Its one-row orders hold for layers of at least 400 multiply-adds: obs_dim >= 12.)
    """
    k = _active
    ok = k is not None and hidden == k.HIDDEN and batch_size == k.BATCH and 12 <= obs_dim <= k.MAX_INPUT
    return k if ok else None


def step_module() -> object | None:
    """The kernel module when learners and environments made now take the compiled step (``"c"``), else None
    (``"c-update"``, ``"torch"``, or not built): :class:`env_server.mnt_core.MNTBatch` steps and observes by it."""
    return _active if _step else None


def step_for(k) -> object | None:
    """The kernel module ``k`` (of :func:`for_shape`) when learners made now also take its compiled step around
    the update (decide, replay writes, minibatch rows), else None: that step in numpy, the oracle the tests
    compare the compiled one against."""
    return k if _step else None


@contextmanager
def use(path: str) -> Iterator[None]:
    """Learners made inside take ``path``; for tests and benchmarks. ``"c"`` (needs the built kernel): the
    compiled step; ``"c-update"``: the kernel's update and forwards with the numpy step around them (the
    compiled step's oracle, the same bits); ``"torch"``: the torch path."""
    global _active, _step
    if path not in ("c", "c-update", "torch"):
        raise ValueError(f"path must be 'c', 'c-update' or 'torch', got {path!r}")
    if path != "torch":
        from agent_node import _kernel as chosen
    else:
        chosen = None
    before = _active, _step
    _active, _step = chosen, path != "c-update"
    try:
        yield
    finally:
        _active, _step = before


def builds() -> list[str]:
    """The kernel's builds this CPU can run, the widest (the one its calls run unless ``KTH_KERNEL`` names
    another) first; [] when the kernel is not built."""
    try:
        from agent_node import _kernel
    except ImportError:
        return []
    return _runnable(_kernel.BEST_ISA)


@contextmanager
def build(isa: str) -> Iterator[None]:
    """Kernel calls inside run the build ``isa`` (one of :func:`builds`; the same bits on every build), then
    :data:`CHOSEN_BUILD` again; for tests and benchmarks."""
    if isa not in builds():
        raise ValueError(f"kernel build {isa!r} cannot run here (this CPU runs: {', '.join(builds()) or 'none'})")
    from agent_node import _kernel

    _kernel.use_isa(isa)
    try:
        yield
    finally:
        _kernel.use_isa(CHOSEN_BUILD)
