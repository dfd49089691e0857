"""The one package that owns the zarr store: :mod:`.layout` (names on disk), :mod:`.arrays` (worker-side
block I/O), :mod:`.liveness` (who is alive), :mod:`.objects` (staging and committed outputs), :mod:`.base`
(what every store shares), :mod:`.local` (the store on a disk), :mod:`.records` (run records),
:mod:`.gc`, :mod:`.remote` (fsspec URLs).

Layout under the store root::

    objects/<task>/<key>/        a committed task output: a zarr group, one member per output,
                                 and the marker ``_fishflow.json`` (written last, before the rename)
    staging/<task>-<key>-<rand>/  an output being written (owner host and pid in _owner.json, there from
                                 the folder's first moment on); never read
    quarantine/<task>-<key>-<rand>/  a committed output found damaged (files missing, marker unreadable),
                                 set aside by the run that found it, which recomputes it; removed by gc
    refs/<task>.json             what the last run of each flow task used (for ``status``)
    runs/<run>.json              run records; runs/<run>-dask-report.html
    sweeps/<sweep>.csv           sweep metric tables

An output is committed atomically: every chunk write finishes, the driver writes the marker, and the
staging folder is renamed into ``objects/``. Only the driver writes metadata; dask tasks receive store
*locations* (paths or URLs) and write chunk-aligned blocks with :func:`write_block`.

A store at an fsspec URL (``s3://bucket/store``; :func:`open_store`) has no atomic rename, so each
attempt writes straight into its own folder and the marker, one object written last, commits it::

    objects/<task>/<key>/<attempt>/     attempt = <time ns, hex>-<rand>; ``_owner.json`` first,
                                        the outputs, then ``_fishflow.json``
    refs/, runs/, sweeps/               as above, each file written whole (object puts are atomic)

An attempt without the marker is never read; the earliest committed attempt of a key is the output
(two runs racing on one key write identical data, and ``gc`` drops the later copy).
"""
from __future__ import annotations

from .arrays import (  # noqa: F401
    create_array,
    is_url,
    iter_row_blocks,
    local_output,
    open_array,
    read_block,
    read_rows,
    read_symmetric,
    write_behind,
    write_block,
    write_chunk,
)
from .base import BaseStore  # noqa: F401
from .gc import Collector  # noqa: F401
from .layout import FIRST, MARKER, OWNER, SUBFOLDERS  # noqa: F401
from .liveness import GC_HEARTBEAT, HEARTBEAT, RUN_MAX_AGE, STALE_AFTER, cpu_seconds, process_start  # noqa: F401
from .local import Store  # noqa: F401
from .objects import Committed, Damaged, Staging  # noqa: F401
from .records import RunRecords  # noqa: F401
from .remote import RemoteStore, _RemoteCommitted, open_store  # noqa: F401

__all__ = ['BaseStore', 'Collector', 'Committed', 'Damaged', 'FIRST', 'GC_HEARTBEAT', 'HEARTBEAT', 'MARKER',
           'OWNER', 'RUN_MAX_AGE', 'RemoteStore', 'RunRecords', 'STALE_AFTER', 'SUBFOLDERS',
           'Staging', 'Store', 'create_array', 'is_url', 'iter_row_blocks',
           'local_output', 'open_array', 'open_store', 'cpu_seconds', 'process_start', 'read_block', 'read_rows',
           'read_symmetric', 'write_behind', 'write_block', 'write_chunk']
