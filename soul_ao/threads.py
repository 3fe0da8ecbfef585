"""BLAS threading of loop processes.

The loop's matrix-vector products are small and memory-bound: a second BLAS thread gains little and,
with four node processes on two cores, makes everything wait (measured: 420 -> 53 frames/s for the
in-process loop on a busy machine). Loop processes therefore run one BLAS thread, set at run time
with threadpoolctl (environment variables only work before numpy is imported). ``SOUL_AO_BLAS_THREADS``
overrides the count.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits


def limit_blas_threads() -> int:
    """Limit BLAS to ``$SOUL_AO_BLAS_THREADS`` threads (default 1) for the rest of the process."""
    count = int(os.environ.get("SOUL_AO_BLAS_THREADS", "1"))
    threadpool_limits(limits=count, user_api="blas")
    return count
