"""Work on a Dask cluster (``--cluster ADDRESS``, or ``local`` for a cluster of the local
cores): stores made in shards, each shard a task written into a folder beside the output and
the shards merged into the output when all are done (:mod:`perceptcore.data.shards`), and
recordings tracked a task each (:mod:`perceptcore.commands.track_batch`).

Dask is imported only here, and only with ``--cluster``: without it nothing changes. A remote
cluster's workers must have perceptcore installed and see the output's folder (a shared file
system, as on a Slurm cluster). A task that fails is run once more; a shard that fails again
stops the run with one line naming it, and no output is left; a recording that fails again is
reported in the batch's summary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from ._io import progress_bar, temporary_beside
from .data.shards import Shard, merge

LOCAL = "local"
RETRIES = 1  # a shard's task is run again once (a worker lost, a transient error)
CONNECT_TIMEOUT = "20s"  # how long to try to reach a scheduler


@contextlib.contextmanager
def connect(address: str, workers: int | None = None) -> Iterator[object]:
    """A Dask ``Client`` of the scheduler at ``address`` (``tcp://host:8786``), or of a local
    cluster of ``workers`` processes (default: one a core) on the loopback for
    ``local``; closed (the local cluster stopped) on leaving."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("--cluster needs Dask: pip install 'perceptcore[cluster]'") from None
    if address != LOCAL:
        if workers is not None:
            raise ValueError(f"--workers sets the size of a local cluster; the cluster at {address} has its own")
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as err:
            raise ValueError(f"cannot reach the Dask scheduler at {address!r} ({err})") from None
        with client:
            yield client
        return
    cluster = LocalCluster(
        n_workers=workers or os.cpu_count() or 1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        # No dashboard, and the scheduler's HTTP endpoint on a free port rather than 8787.
        dashboard_address="127.0.0.1:0",
        scheduler_kwargs={"dashboard": False},
    )
    with cluster, Client(cluster) as client:
        yield client


def run_each(
    function: Callable, items: list, *, address: str, workers: int | None = None, progress: bool = True, unit="task"
) -> list:
    """``function(item)`` for every item, a task each on the cluster at ``address`` (retried
    once, as a shard); each item's result, or the exception its task raised, in the items'
    order. A failed item does not stop the others."""
    from dask.distributed import as_completed

    results: list = [None] * len(items)
    with connect(address, workers) as client:
        tag = uuid.uuid4().hex[:8]
        keys = [f"{unit}-{i}-{tag}" for i in range(len(items))]
        futures = client.map(function, items, key=keys, retries=RETRIES, pure=False)
        index = {key: i for i, key in enumerate(keys)}
        with progress_bar(total=len(items), unit=unit, desc=f"{unit}s", enabled=progress) as bar:
            for future in as_completed(futures):
                i = index[future.key]
                results[i] = future.result() if future.status == "finished" else future.exception()
                bar.update(1)
    return results


def run_shard(function: Callable, args: tuple, settings, shard: Shard, path: str) -> str:
    """``function(*args, path, settings with shard)``, quietly: a shard's task on a worker
    (``sim.generate``, ``lerobot.import_lerobot``, ``rosbag.import_rosbags``)."""
    return str(function(*args, path, dataclasses.replace(settings, shard=shard), progress=False))


def worker_count(client) -> int:
    """The threads of the cluster's workers: the tasks it runs at once."""
    return max(1, sum(client.nthreads().values()))


def make_in_shards(
    make: Callable[[Shard, str], object],
    out: str | os.PathLike,
    *,
    address: str,
    shards: int | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Writes the store at ``out`` as ``shards`` parts (default: one per worker of the cluster),
    ``make(shard, path)`` writing each on the cluster at ``address``, then merges them.

    Args:
        make: writes shard ``shard`` into the store ``path``; a top-level function or a
            ``functools.partial`` of one, so that it reaches the workers.
        out: the store to write.
        address: the Dask scheduler's address, or ``local``.
        shards: how many parts.
        workers: the local cluster's processes (only with ``local``).
        progress: show a progress bar over the shards and the merge.

    Returns:
        The merged store's path.
    """
    out = Path(out)
    folder = temporary_beside(out).with_suffix(".shards")
    with connect(address, workers) as client:
        count = shards or worker_count(client)
        Shard(0, count)  # checks the count
        folder.mkdir()
        try:
            tag = uuid.uuid4().hex[:8]
            paths = [str(folder / f"shard-{i:05d}-of-{count:05d}.h5") for i in range(count)]
            futures = [
                client.submit(
                    make, Shard(i, count), path, key=f"shard-{i}-of-{count}-{tag}", retries=RETRIES, pure=False
                )
                for i, path in enumerate(paths)
            ]
            _wait(client, futures, count, progress)
            return merge(paths, out, progress=progress)
        finally:
            shutil.rmtree(folder, ignore_errors=True)


def _wait(client, futures: list, count: int, progress: bool) -> None:
    """Waits for every shard's task; the first that fails (after its retry) cancels the rest and
    raises a ValueError naming it."""
    from dask.distributed import as_completed

    index = {future.key: i for i, future in enumerate(futures)}
    with progress_bar(total=count, unit="shard", desc="shards", enabled=progress) as bar:
        for future in as_completed(futures):
            if future.status != "finished":
                error = future.exception()
                client.cancel(futures)
                raise ValueError(f"shard {index[future.key]}/{count} failed on the cluster: {error}")
            bar.update(1)
