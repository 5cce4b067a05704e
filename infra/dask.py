"""Dask clients: a local cluster by default, or an existing one from ``--dask-address`` /
``$CIRCLE_DASK_ADDRESS``.

Per-clip work fans out as plain Dask tasks inside coarse Prefect tasks, so Dask workers never need a
Prefect server (a DaskTaskRunner without a real server starts one temporary server per worker —
STACK-NOTES). Workers of an external cluster must run the same venv (they import circle_core).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

ENV_ADDRESS = "CIRCLE_DASK_ADDRESS"


def dask_address(address: str | None = None) -> str | None:
    return address or os.environ.get(ENV_ADDRESS) or None


@contextmanager
def dask_client(address: str | None = None, n_workers: int | None = None,
                memory_limit: str = "4GiB") -> Iterator:
    """Yield a ``distributed.Client``: connected to ``address`` or to a fresh local cluster.

    The local cluster uses processes with one thread each (torch/numpy already vectorise inside a
    task), bound to 127.0.0.1, dashboard off.
    """
    import logging

    from distributed import Client, LocalCluster

    # Prefect's logging config would otherwise print every scheduler INFO line on the console
    for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core",
                 "distributed.worker", "distributed.http"):
        logging.getLogger(name).setLevel(logging.WARNING)
    address = dask_address(address)
    if address:
        client = Client(address, timeout="30s")
        try:
            yield client
        finally:
            client.close()
        return
    n = n_workers or max(1, min(os.cpu_count() or 1, 4))
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, memory_limit=memory_limit,
                           silence_logs=40)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()
