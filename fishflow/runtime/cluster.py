"""The thin dask adapter: which scheduler runs the work, and how flow tasks become named dask keys."""
from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import os
import sys
import time

import dask

from ..errors import FishflowError

__all__ = ["connect", "Runner", "check_environment", "text_progress"]


def _one_thread_plugin(preload=()):
    """The worker plugin that holds every worker to one thread (BLAS, OpenMP, OpenCV, torch) and imports
    the modules ``preload`` names while the cluster starts."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class OneThread(WorkerPlugin):
        """Libraries use one thread per worker: the cluster supplies the parallelism."""

        name = "fishflow-one-thread"

        def setup(self, worker=None):
            import os
            import sys

            import cv2

            # However the worker was started (a LocalCluster's or a `dask worker` nanny sets these
            # before it starts; `dask worker --no-nanny` does not): BLAS and OpenMP libraries loaded
            # from now on read these, those loaded already are limited through threadpoolctl. A
            # distance map's GEMM tiles differ in their last bits on another BLAS thread count.
            for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "BLIS_NUM_THREADS",
                        "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS"):
                os.environ[var] = "1"
            try:
                from threadpoolctl import threadpool_limits
            except ImportError:
                pass
            else:
                threadpool_limits(limits=1)
            cv2.setNumThreads(1)
            if "torch" in sys.modules:
                sys.modules["torch"].set_num_threads(1)
            try:  # a worker without fishflow gets no work at all (same_source_plugin)
                from fishflow.runtime.cluster import keep_big_arrays_on_the_heap
            except ImportError:
                return
            keep_big_arrays_on_the_heap()
            # The task modules (zarr, OpenCV, scikit-image: about 1 s on the 2-core development VM),
            # imported while the cluster starts rather than inside a run's first task. Only a head
            # start: a module that fails here fails again, with its own error, in the task that needs it.
            import importlib

            for name in preload:
                with contextlib.suppress(Exception):
                    importlib.import_module(name)

    return OneThread()


def keep_big_arrays_on_the_heap():
    """glibc keeps blocks up to 256 MiB on the heap and trims it lazily, so a frame-sized array
    reuses warm memory instead of being a fresh mmap that page-faults in.

    What the LocalCluster's MALLOC_* environment does for its workers, for the driver (the
    ``sync`` and ``threads`` schedulers run tasks there) and for workers that fishflow did not
    start (an external ``--scheduler`` cluster's nanny sets MALLOC_TRIM_THRESHOLD_=65536, which
    switches glibc's adaptive threshold off). Measured in such a worker: 2.7 ms against 0.34 ms
    per frame for ``segment.difference``. A no-op without glibc.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, 1 << 28)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


def _wait_some(futures, timeout):
    """Until one more future has finished (or failed), or ``timeout`` seconds: the bar's last line comes
    when the work ends, not up to a polling interval later."""
    from distributed import wait

    pending = [f for f in futures if not f.done()]
    if not pending:
        return
    try:
        wait(pending, timeout=timeout, return_when="FIRST_COMPLETED")
    except (TimeoutError, asyncio.TimeoutError):  # the same class from Python 3.11 on
        pass
    except Exception:  # noqa: BLE001 - a cancelled future or a lost scheduler: the loop above sees it
        time.sleep(timeout)


def text_progress(futures, width=40, interval=0.1, out=None):
    """A text progress bar over distributed futures, until every one has finished or one has failed.

    ``distributed.progress`` waits for the keys to reach the scheduler's task table, so it hangs
    for good when the scheduler rejects the graph (one that cannot unpickle fishflow's functions).
    Here a failed (or rejected, or cancelled) future ends the bar at once, and ``gather`` raises
    its error without waiting for the rest of the work.
    """
    out = out or sys.stdout
    live = getattr(out, "isatty", lambda: False)()  # a pipe or log file gets the final line only
    n, t0 = len(futures), time.perf_counter()
    while True:
        done = sum(f.done() for f in futures)
        failed = any(f.status in ("error", "cancelled") for f in futures)
        end = done == n or failed
        if live or end:
            out.write(f"{chr(13) if live else ''}{_bar(done, n, time.perf_counter() - t0, width)}"
                      f"{chr(10) if end else ''}")
            out.flush()
        if end:
            return
        _wait_some(futures, interval)


def _bar(done, n, seconds, width):
    filled = width * done // max(n, 1)
    return f"[{'#' * filled}{' ' * (width - filled)}] | {100 * done // max(n, 1):3d}% Completed | {seconds:5.1f}s"


def _local_progress(delayeds, scheduler, out=None, width=40):
    """``dask.compute`` on an in-process scheduler (sync, threads) with the same bar as
    :func:`text_progress`: dask's ProgressBar where the output is a terminal, else the final line
    only (a log gets no carriage-return updates)."""
    out = out or sys.stdout
    if getattr(out, "isatty", lambda: False)():
        from dask.diagnostics import ProgressBar

        with ProgressBar(out=out, width=width):
            return list(dask.compute(*delayeds, scheduler=scheduler))
    t0 = time.perf_counter()
    result = list(dask.compute(*delayeds, scheduler=scheduler))
    out.write(_bar(1, 1, time.perf_counter() - t0, width) + "\n")
    out.flush()
    return result


# Sent as code (its module exists nowhere, so cloudpickle pickles it by value): the remote process runs
# it even when it cannot import fishflow, which is what it finds out. The hash covers every source file
# of the package: task results are stored under the driver's code fingerprint, so a worker running
# other code (an older checkout with the same version number) must not compute them.
_PROBE = r"""
def fishflow_source():
    import hashlib, os
    try:
        import fishflow
    except Exception as e:
        return "cannot import fishflow (" + type(e).__name__ + ": " + str(e) + ")"
    root = os.path.dirname(os.path.abspath(fishflow.__file__))
    h = hashlib.sha256()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, root).encode() + b"\0")
                with open(path, "rb") as f:
                    h.update(f.read() + b"\0")
    return "fishflow " + fishflow.__version__ + " source " + h.hexdigest()[:12]
"""


def _probe():
    ns = {"__name__": "fishflow_probe"}
    exec(_PROBE, ns)
    return ns["fishflow_source"]


@functools.lru_cache(maxsize=1)
def _my_source() -> str:
    """This process's answer to the probe (its fishflow version and source hash), computed once."""
    return _probe()()


def source_resource() -> str:
    """The dask worker resource that says a worker runs this process's fishflow source."""
    return "fishflow_source_" + _my_source().rsplit(" ", 1)[1]


def same_source_plugin():
    """A worker plugin, sent by value, that gives every worker of an external cluster running this
    process's fishflow source (those now and those that join or restart later) the resource
    :func:`source_resource`, which each task of a run requires. A worker without it (another
    fishflow, or none) never gets a task: no result is stored under this code's keys that other code
    computed. An adaptive cluster still sees the tasks waiting and scales up."""
    from distributed.diagnostics.plugin import WorkerPlugin

    source, resource = _my_source(), source_resource()

    class SameSource(WorkerPlugin):
        name = f"fishflow-same-source-{resource}"

        async def setup(self, worker=None):
            ns = {"__name__": "fishflow_probe"}
            exec(_PROBE, ns)
            if ns["fishflow_source"]() == source:
                await worker.set_resources(**{resource: 1e9})

    return SameSource()


def check_environment(client, address, workers=None) -> set:
    """The scheduler and every connected worker import the fishflow this process runs, the same
    source files (the task graphs name its functions, and outputs are keyed by this process's code);
    otherwise one clear error instead of a graph the scheduler cannot read or outputs from other code.

    ``workers`` (addresses): probe only these, not the scheduler (workers that joined since the last
    check; :class:`Runner` checks them before each computation). Returns the workers that answered
    alike; one that cannot answer (closing or restarting) is skipped and asked again next time.
    """
    probe, mine = _probe(), _my_source()
    found = [] if workers is not None else [("the scheduler", client.run_on_scheduler(probe))]
    answers = client.run(probe, on_error="return", **({} if workers is None else {"workers": sorted(workers)}))
    found += sorted((f"worker {w}", v) for w, v in answers.items() if isinstance(v, str))
    wrong = [(where, v) for where, v in found if v != mine]
    if wrong:
        where, got = wrong[0]
        has = got if got.startswith("cannot") else f"runs {got}"
        more = f" (and {len(wrong) - 1} more)" if len(wrong) > 1 else ""
        raise FishflowError(f"dask scheduler {address!r}: {where}{more} {has}, this process {mine}; "
                            "install the same fishflow where the scheduler and its workers run")
    return {w for w, v in answers.items() if v == mine}


class Runner:
    """Runs lists of dask delayed objects on the chosen scheduler, with a progress bar."""

    def __init__(self, client=None, scheduler="sync", progress=True, checked=None, address=None):
        self.client, self.scheduler, self.progress = client, scheduler, progress
        # an external cluster: the workers whose fishflow is known to be this one (None: not checked,
        # a cluster this process started itself)
        self._checked, self._address = checked, address

    def _check_new_workers(self):
        new = set(self.client.nthreads()) - self._checked
        if new:
            self._checked |= check_environment(self.client, self._address, new)

    def compute(self, delayeds, progress=None):
        delayeds = list(delayeds)
        if not delayeds:
            return []
        if self.client is None:
            if not (self.progress if progress is None else progress):
                return list(dask.compute(*delayeds, scheduler=self.scheduler))
            return _local_progress(delayeds, self.scheduler)
        restrict = {}
        if self._checked is not None:
            self._check_new_workers()  # a worker that joined since the last computation: one clear error
            # ...and one that joins during this computation runs its tasks only once its own check (the
            # plugin of same_source_plugin) has found this fishflow there and given it the resource
            restrict = {"resources": {source_resource(): 1}}
        futures = self.client.compute(delayeds, **restrict)
        try:
            if self.progress if progress is None else progress:
                text_progress(futures)
            return self.client.gather(futures)
        except BaseException:  # interrupted, or one task failed: the others need not go on
            if self.lost() is None:  # a client that lost its scheduler would wait out its reconnection
                with contextlib.suppress(Exception):
                    self.client.cancel(futures)
            raise

    def lost(self, error: BaseException | None = None) -> str | None:
        """Where the dask scheduler was, if this runner's client has lost it (the scheduler or its
        machine went away: the client then cancels every future and tries to reconnect), or ``error``
        is a future cancelled for that reason (the client may have reconnected since, to a scheduler
        that knows nothing of the run); else None."""
        if self.client is None:
            return None
        cancelled, seen = False, set()
        while error is not None and not cancelled and id(error) not in seen:
            seen.add(id(error))
            cancelled = getattr(error, "reason", None) == "scheduler-connection-lost"
            error = error.__cause__ or error.__context__
        if not cancelled and self.client.status in ("running", "newly-created"):
            return None
        return self._address or getattr(self.client.scheduler, "address", None) or "the local cluster"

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


def check_scheduler(scheduler: str):
    """Raise FishflowError unless ``scheduler`` is one of ours or looks like an address (has a ':')."""
    if scheduler in ("local", "sync", "threads", "synchronous") or ":" in scheduler:
        return
    from ..errors import did_you_mean

    raise FishflowError(f"--scheduler {scheduler!r} is not 'local', 'threads', 'sync' or a scheduler address "
                        f"(tcp://host:port){did_you_mean(scheduler, ('local', 'threads', 'sync'), list_allowed=False)}")


@contextlib.contextmanager
def connect(scheduler: str = "local", *, dashboard: bool = False, progress: bool = True, n_workers=None,
            preload=()):
    """Yield a :class:`Runner` for ``scheduler``: ``local`` (a LocalCluster sized to the machine, the
    default), ``threads`` or ``sync`` (in-process), or the address of a running dask scheduler. The
    workers import the modules named in ``preload`` as they start (the tasks', for a head start)."""
    if scheduler in ("sync", "threads", "synchronous"):
        yield Runner(None, "sync" if scheduler != "threads" else "threads", progress)
        return
    check_scheduler(scheduler)
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    # a client whose scheduler went away logs its failed reconnection, traceback and all: the run says
    # it in one line (Runner.lost)
    logging.getLogger("distributed.client").setLevel(logging.CRITICAL)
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
                               silence_logs=logging.CRITICAL)  # task errors: the driver reports them
        client = Client(cluster)
    else:
        timeout = dask.config.get("distributed.comm.timeouts.connect")  # dask's own setting (30 s)
        try:
            client = Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as e:
            raise FishflowError(f"cannot reach dask scheduler {scheduler!r}: {e} (give host:port of a "
                                f"running 'dask scheduler', or 'local', 'threads' or 'sync'; a connection "
                                f"waits up to {timeout}, dask config distributed.comm.timeouts.connect)") from None
        cluster = None
        try:
            checked = check_environment(client, scheduler)
        except BaseException:
            client.close()
            raise
    runner = None
    try:
        client.register_plugin(_one_thread_plugin(tuple(preload)), name="fishflow-one-thread")
        if cluster is None:
            plugin = same_source_plugin()
            client.register_plugin(plugin, name=plugin.name)
        runner = Runner(client, "distributed", progress, **({} if cluster is not None else
                                                            {"checked": checked, "address": scheduler}))
        yield runner
    finally:
        if runner is not None and runner.lost():
            with contextlib.suppress(Exception):  # nothing to tell a scheduler that is gone
                client.close(timeout=2)
        else:
            client.close()
        if cluster is not None:
            cluster.close()
