"""The Dask cluster a campaign runs on: a LocalCluster on this machine, or an existing scheduler.

:func:`connect` gives a :class:`Cluster`: the client, the dashboard link (printed, and drawn by
bokeh, a dependency), how many worker threads the cluster has (the campaign sizes its batches
for them), and a warning when no worker has joined within ``wait_s``: a scheduler without workers
would otherwise leave the campaign at 0 % with no hint. An address where no scheduler answers is a
:class:`SchedulerUnreachable` with one line that names it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dask.distributed import Client, LocalCluster

WAIT_FOR_WORKERS_S = 5.0
CONNECT_TIMEOUT_S = 10.0


class SchedulerUnreachable(RuntimeError):
    """No Dask scheduler answered at the address given (``--scheduler``)."""


@dataclass
class Cluster:
    client: Client
    local: LocalCluster | None
    where: str

    @property
    def dashboard(self) -> str | None:
        try:
            return self.client.dashboard_link
        except Exception:  # a scheduler started without a dashboard
            return None

    def threads(self) -> int:
        """Worker threads that have joined the scheduler (each runs one batch at a time)."""
        workers = self.client.scheduler_info(n_workers=-1).get("workers", {})
        return sum(int(w.get("nthreads", 1)) for w in workers.values())

    def wait_for_workers(self, wait_s: float) -> int:
        """The worker threads once at least one has joined, or 0 after ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            threads = self.threads()
            if threads or time.monotonic() >= deadline:
                return threads
            time.sleep(0.2)

    def close(self) -> None:
        self.client.close()
        if self.local is not None:
            self.local.close()


def connect(
    scheduler: str | None,
    workers: int,
    log: Callable[[str], object] = print,
    wait_s: float = WAIT_FOR_WORKERS_S,
) -> Cluster:
    """A client of ``scheduler``, or of a new LocalCluster of ``workers`` processes on 127.0.0.1;
    prints the dashboard link, and warns if no worker has joined within ``wait_s``."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S:g}s")
        except (OSError, ValueError) as exc:  # refused, timed out, or not an address
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SchedulerUnreachable(
                f"cannot reach the Dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S:g} s: {reason}"
            ) from None
        cluster = Cluster(client, None, scheduler)
    else:
        local = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",  # a free loopback port; its link is printed below
            silence_logs=40,
            env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
        )
        cluster = Cluster(Client(local), local, f"LocalCluster, {workers} worker(s) on 127.0.0.1")
    if cluster.dashboard:
        log(f"Dask dashboard: {cluster.dashboard}")
    if cluster.wait_for_workers(wait_s) == 0:
        log(
            f"warning: no Dask worker has joined the scheduler at {cluster.where} after {wait_s:g} s; "
            f"the campaign waits until one does (start one with `dask worker {scheduler or 'ADDRESS'}`)"
        )
    return cluster
