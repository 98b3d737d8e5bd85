"""A run computes with one BLAS thread whatever the machine (bench/bench_determinism.py measured why)."""

from threadpoolctl import threadpool_info

from scanfleet.determinism import deterministic, single_blas_thread


def _blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


def test_blas_runs_on_one_thread_inside_and_the_old_limit_returns_after():
    import numpy as np

    np.ones((4, 4)) @ np.ones((4, 4))  # load the BLAS
    before = _blas_threads()
    with single_blas_thread():
        assert _blas_threads() <= {1}
    assert _blas_threads() == before


def test_the_run_entry_point_is_wrapped():
    from scanfleet.run.pipeline import run_reconstruction

    seen = deterministic(_blas_threads)()
    assert seen <= {1}
    assert getattr(run_reconstruction, "__wrapped__", None) is not None  # functools.wraps of `deterministic`
