"""The thin dask adapter: which scheduler runs the work, and how flow tasks become named dask keys."""
from __future__ import annotations

import contextlib
import logging
import os

import dask

from .errors import FishflowError

__all__ = ["connect", "Runner"]


def _one_thread_plugin():
    from distributed.diagnostics.plugin import WorkerPlugin

    class OneThread(WorkerPlugin):
        """Libraries use one thread per worker: the cluster supplies the parallelism."""

        name = "fishflow-one-thread"

        def setup(self, worker=None):
            import sys

            import cv2

            cv2.setNumThreads(1)
            if "torch" in sys.modules:
                sys.modules["torch"].set_num_threads(1)

    return OneThread()


class Runner:
    """Runs lists of dask delayed objects on the chosen scheduler, with a progress bar."""

    def __init__(self, client=None, scheduler="sync", progress=True):
        self.client, self.scheduler, self.progress = client, scheduler, progress

    def compute(self, delayeds, progress=None):
        delayeds = list(delayeds)
        if not delayeds:
            return []
        if self.client is None:
            return list(dask.compute(*delayeds, scheduler=self.scheduler))
        futures = self.client.compute(delayeds)
        if self.progress if progress is None else progress:
            from distributed import progress as dprogress

            dprogress(futures)
            print(flush=True)
        return self.client.gather(futures)

    @property
    def parallelism(self) -> int:
        """How many tasks run at once: the cluster's worker threads, or this machine's cores."""
        if self.client is not None:
            try:
                return max(1, sum(self.client.nthreads().values()))
            except Exception:  # noqa: BLE001 - a scheduler that cannot answer: assume one machine
                pass
        return 1 if self.scheduler == "sync" else (os.cpu_count() or 1)

    @property
    def dashboard_link(self):
        return getattr(self.client, "dashboard_link", None) if self.client else None


@contextlib.contextmanager
def connect(scheduler: str = "local", *, dashboard: bool = False, progress: bool = True, n_workers=None):
    """Yield a :class:`Runner` for ``scheduler``: ``local`` (a LocalCluster sized to the machine, the
    default), ``threads`` or ``sync`` (in-process), or the address of a running dask scheduler."""
    if scheduler in ("sync", "threads", "synchronous"):
        yield Runner(None, "sync" if scheduler != "threads" else "threads", progress)
        return
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler == "local":
        # distributed sets MALLOC_TRIM_THRESHOLD_=65536 in workers, which also switches off glibc's
        # dynamic mmap threshold: every frame-sized array is then a fresh mmap that page-faults in
        # (measured: ~15-25% of ingest time). Keep big arrays on the heap and trim lazily instead.
        dask.config.set({"distributed.nanny.pre-spawn-environ": {
            "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1,
            "MALLOC_MMAP_THRESHOLD_": 1 << 28, "MALLOC_TRIM_THRESHOLD_": 1 << 30}})
        n = n_workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:8787" if dashboard else "127.0.0.1:0",
                               silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as e:
            raise FishflowError(f"cannot reach dask scheduler {scheduler!r}: {e} (give host:port of a "
                                "running 'dask scheduler', or 'local')") from None
        cluster = None
    try:
        client.register_plugin(_one_thread_plugin(), name="fishflow-one-thread")
        yield Runner(client, "distributed", progress)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
