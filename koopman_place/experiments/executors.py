"""Executors of task units: in process, a local process pool (loky) or Dask."""

import functools
import os




__all__ = []


class _InProcess:
    """Executor stand-in for workers=1: runs a unit when its result is asked for."""

    def __init__(self, progress):
        self.progress = progress

    def submit(self, fn, unit, *args, **kwargs):
        return _Deferred(functools.partial(fn, unit, *args, on_record=self.progress.record,
                                           **kwargs))

    def shutdown(self):
        pass


class _Deferred:
    def __init__(self, call):
        self.call = call

    def done(self):
        return True

    def result(self):
        return self.call()


def _local_pool(workers):
    from joblib.externals.loky import get_reusable_executor
    one = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    return get_reusable_executor(max_workers=workers, env=one, reuse=False, timeout=60)


class _LokyEngine:
    def __init__(self, workers):
        self.pool = _local_pool(workers)

    def submit(self, fn, unit, *args, **kwargs):
        return self.pool.submit(fn, unit, *args, parent_pid=os.getpid(), **kwargs)

    def shutdown(self, kill=False):
        self.pool.shutdown(wait=not kill, kill_workers=kill)


class _DaskEngine:
    def __init__(self, address, workers):
        try:
            import distributed
        except ImportError as exc:          # pragma: no cover - depends on the environment
            raise ImportError("engine='dask' needs the distributed package: "
                              "pip install koopman_place[dask]") from exc
        self.cluster = None
        if address is None:
            self.cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                                    processes=True, dashboard_address=None)
            address = self.cluster.scheduler_address
        self.client = distributed.Client(address)

    def submit(self, fn, unit, *args, **kwargs):
        return self.client.submit(fn, unit, *args, pure=False, priority=int(unit.cost * 1000),
                                  **kwargs)

    def shutdown(self, kill=False):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
