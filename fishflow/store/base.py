"""What every fishflow store is, wherever it lives: its run records and gc protocol (written over the few
file operations each store implements), and what this handle found damaged."""
from __future__ import annotations

from .gc import Collector
from .objects import Committed, Staging
from .records import RunRecords


class BaseStore(RunRecords, Collector):
    """A store's common part. A subclass implements where things live and how an output is committed:
    :class:`~fishflow.store.local.Store` on a disk (commit by rename), and
    :class:`~fishflow.store.remote.RemoteStore` at an fsspec URL (commit by a marker per attempt)."""

    def __init__(self, url_root: str, mode: str = "w"):
        self.url_root = url_root
        self.mode = mode
        self._damaged: dict = {}  # (task, key) -> why its committed output was found damaged
        self._bad_refs: set = set()  # tasks whose ref could not be read

    def damage(self, task_id, key) -> str | None:
        """Why the committed output of ``task_id`` at ``key`` was found damaged by this store handle, or
        None."""
        return self._damaged.get((task_id, key))

    def ref_damaged(self, task_id) -> bool:
        """Whether :meth:`read_ref` found the ref of ``task_id`` unreadable."""
        return task_id in self._bad_refs

    # -- what each store implements
    def where(self, task_id, key) -> str:
        """Where the output of ``task_id`` at ``key`` lives, for a message."""
        raise NotImplementedError

    def committed(self, task_id, key) -> Committed | None:
        """The committed output of ``task_id`` at ``key``, or None."""
        raise NotImplementedError

    def staging(self, task_id, key) -> Staging:
        """A new attempt at the output of ``task_id`` at ``key``, committed by its ``commit``."""
        raise NotImplementedError

    def clean_staging(self, keys=None) -> list[str]:
        """Remove what dead runs left of their attempts; returns what went."""
        raise NotImplementedError

    def write_ref(self, task_id, info: dict):
        raise NotImplementedError

    def read_ref(self, task_id) -> dict | None:
        raise NotImplementedError

    def put_text(self, rel: str, text: str) -> str:
        """Write ``text`` whole to the store's file ``rel`` (``runs/<id>.json``); returns where it went."""
        raise NotImplementedError

    def put_file(self, local: str, rel: str) -> str:
        raise NotImplementedError

    def read_text(self, rel: str) -> str:
        raise NotImplementedError

    def has_file(self, rel: str) -> bool:
        raise NotImplementedError

    def file_location(self, rel: str) -> str:
        raise NotImplementedError

    def remove_file(self, rel: str):
        raise NotImplementedError

    def run_path(self, run_id, suffix=".json") -> str:
        raise NotImplementedError

    def report_dir(self, name: str):
        raise NotImplementedError

    def report_page(self, name: str) -> str:
        raise NotImplementedError

    def gc(self, keep_runs: int = 5) -> list[str]:
        """Remove what no recent run, run in progress, reader or ref refers to; returns what went."""
        raise NotImplementedError

    def _named_json(self, sub) -> list[tuple[str, object]]:
        """``(file name, record)`` of the JSON records in the store's folder ``sub``, in name order; a torn
        or vanished one is skipped."""
        raise NotImplementedError

    def _refs(self):
        """``(task, ref)`` for every ref; ref None where it cannot be read."""
        raise NotImplementedError
