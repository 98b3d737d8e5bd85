"""What keeps a run's results independent of the machine's threads and timing.

Measured (bench/bench_determinism.py, smoke studio run, V6): two runs of the same config in fresh processes store
identical outputs at every stage; with 2 BLAS threads instead of 1, the `segment` stage's features, objectness
and top scores differed in their last bits (OpenBLAS splits a float64 matrix product differently across threads),
which is enough to change a reconstruction task and, through the closed loop, every later view. So a run computes
with one BLAS thread, whatever the machine (`single_blas_thread`); Open3D's parallel kernels (ray casting, TSDF
integration, marching cubes after `canonical_mesh`) and torch (one intra-op thread, `gaussians.threads`) were
found thread-count independent, and no decision reads a clock (the OR-tools time limit is 0 by default; a
positive `paths.ortools_time_limit_s` makes tours depend on the machine's speed).

The packaged image models compute with `segment.packaged.threads` threads, one by default
(`fixed_model_threads`): MobileSAM's embedding depends on torch's thread count in its last bits. The compiled
rasterizer's backward deals tiles to threads round-robin, not dynamically, so its gradient sums do not depend on
timing with `gaussians.threads` above one (they did, in the last bits, which the 3DGS training amplifies).

What remains: different CPUs or library versions round differently. Measured with an older CPU's kernels
(bench_determinism.py's setting D; README, Metrics, "Determinism"): the geometry is exact while the views are the
same, the 3DGS map's PSNR moves by a few tenths of a dB, and once a reconstruction task moves so does every later
view; such a run is as different as another run of a nearby layout, so read machine-to-machine differences against
the bench's intervals over seeds.
"""

from __future__ import annotations

import functools
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

F = TypeVar("F", bound=Callable)


@contextmanager
def single_blas_thread() -> Iterator[None]:
    """Within the block, numpy/scipy BLAS and OpenMP pools use one thread (threadpoolctl), then the old limits return."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@contextmanager
def fixed_model_threads(threads: int) -> Iterator[None]:
    """Within the block, torch and OpenCV compute with `threads` threads, then their old counts return.

    MobileSAM's image embedding differs in its last bits between one and two torch threads (measured: 1e-6 of 0.54),
    and torch's count is process-wide (the Gaussian stages set theirs), so a model stage that did not set its own
    would depend on the machine's cores and on which stage ran before it."""
    import cv2
    import torch

    torch_before, cv2_before = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(torch_before)
        cv2.setNumThreads(cv2_before)


def deterministic(fn: F) -> F:
    """Decorator: run fn under `single_blas_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_blas_thread():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
