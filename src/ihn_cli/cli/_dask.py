"""``ihn align --batch FILE --dask ADDRESS``: the batch's chunks aligned on a Dask cluster.

The batch file is read here, line by line as without ``--dask`` (:mod:`ihn_cli.cli._batch`);
each chunk of ``--batch-size`` pairs goes to a worker, which reads the images, aligns them with
its own aligner (loaded once per worker process), writes the OUTPUT column's images and sends
back the chunk's records. The records are printed in input order, exactly those a plain
``--batch`` run prints (``elapsed_ms`` aside), and a pair that fails is an error record.

The paths in the batch file are opened by the workers: on a real cluster they must name the same
files on every machine (a shared file system), relative paths relative to each worker's working
folder. At most :data:`IN_FLIGHT_PER_WORKER` chunks per worker are pending at once, so memory stays
bounded however long the batch.
"""

from __future__ import annotations

import os
from collections import deque

from ..errors import IHNError, InputError, ModelError

__all__ = ["IN_FLIGHT_PER_WORKER", "open_client", "run_batch_dask"]

#: Chunks submitted per worker ahead of the one being printed.
IN_FLIGHT_PER_WORKER = 2

# The aligners of this worker process, by their settings.
_ALIGNERS: dict = {}


def _aligner(spec: dict):
    key = tuple(sorted(spec.items()))
    if key not in _ALIGNERS:
        from ._options import load_aligner

        threads = spec.get("threads")
        if threads:
            import cv2

            cv2.setNumThreads(threads)
        _ALIGNERS[key] = load_aligner(**spec, many=True)
    return _ALIGNERS[key]


def _warm(spec: dict):
    """Run on every worker first: its aligner loaded; None, or ``(exit code, message)``."""
    try:
        _aligner(spec)
    except IHNError as e:
        return e.exit_code, str(e)
    return None


def _remote_chunk(spec: dict, chunk: list, align_kw: dict, min_confidence) -> list:
    """On a worker: one chunk's images read and aligned; its records (:func:`_batch.chunk_records`)."""
    from ._batch import chunk_records, load_entry

    aligner = _aligner(spec)
    side = align_kw.get("max_side") or aligner.pipeline.max_side
    for e in chunk:
        if "error" not in e:
            load_entry(e, side)
    return chunk_records(aligner, chunk, align_kw, min_confidence)


def open_client(address: str):
    """``(client, cluster)``: a ``dask.distributed`` Client and, for ``local``, the LocalCluster
    it started (one single-threaded worker process per core; None for a scheduler's address such
    as ``tcp://host:8786``)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ModelError("--dask needs dask.distributed", hint="pip install 'ihn-cli[dask]'") from None
    import logging

    logging.getLogger("distributed").setLevel(logging.ERROR)  # stderr is for ihn's own lines
    if address == "local":
        cluster = LocalCluster(n_workers=os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        return Client(cluster), cluster
    try:
        return Client(address, timeout="20s"), None
    except (OSError, TimeoutError, ValueError) as e:
        raise InputError(f"cannot reach the Dask scheduler at '{address}': {e}") from None


def run_batch_dask(batch: str, address: str, spec: dict, batch_size: int, align_kw: dict,
                   min_confidence) -> tuple[int, int, dict]:
    """Run a whole batch on a Dask cluster; returns ``(pairs, failed, statuses)`` as
    :func:`ihn_cli.cli._batch.run_batch`. ``spec``: :func:`ihn_cli.cli._options.load_aligner`'s
    arguments (and ``threads``), for each worker's aligner."""
    from ._batch import run_chunks

    client, cluster = open_client(address)
    try:
        errors = [e for e in client.run(_warm, spec).values() if e is not None]
        if errors:  # every worker loads the same model: one message says it
            code, message = errors[0]
            raise (ModelError if code == ModelError.exit_code else IHNError)(message)
        ahead = IN_FLIGHT_PER_WORKER * max(1, len(client.scheduler_info()["workers"]))

        def records_of(chunks):
            """Each chunk submitted as it is read, at most ``ahead`` of the one whose records come next."""
            pending: deque = deque()
            for chunk in chunks:
                pending.append((chunk, client.submit(_remote_chunk, spec, chunk, align_kw, min_confidence,
                                                     pure=False)))
                while len(pending) > ahead:
                    yield _records(*pending.popleft())
            while pending:
                yield _records(*pending.popleft())

        return run_chunks(batch, batch_size, None, records_of)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _records(chunk: list, future) -> list:
    """A submitted chunk's records; where a worker died or the cluster went away, each line's error record."""
    from ..result import error_record

    try:
        return future.result()
    except Exception as e:  # whatever the worker or the connection raised: the chunk's lines fail
        return [error_record(f"the Dask worker failed: {type(e).__name__}: {e}", line=x["line"], source=x["source"],
                             target=x["target"]) for x in chunk]
