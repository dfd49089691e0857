"""The store on a local (or shared) disk: committed objects, staging, refs, files and reports."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
import uuid
from pathlib import Path

from ..errors import FishflowError
from .base import BaseStore
from .gc import LocalCollector
from .layout import MARKER, OWNER, SUBFOLDERS, _check_key, _check_rel, _check_report, _dumps, _safe, _valid_rel
from .liveness import _is_dead
from .objects import Committed, Damaged, Staging
from .records import LocalRecords


class Store(LocalRecords, LocalCollector, BaseStore):
    """A fishflow store at a local path (or ``file://`` URL) that every dask worker can reach."""

    def __init__(self, root, mode="w"):
        """``mode``: ``w`` creates the store if need be (and checks it can be written); ``r`` only reads
        (a store that is not there reads as empty and is not created); ``a`` needs an existing store and
        checks it can be written; ``e`` needs an existing store and writes nothing here (commands that
        only read outputs: a store this user may only read still serves them)."""
        root = str(root)
        if root.startswith("file://"):
            root = root[len("file://"):]
        elif "://" in root:
            raise FishflowError(f"store {root!r}: only local or shared-filesystem paths (or file:// URLs) "
                                "are supported")
        self.root = Path(root).resolve()
        super().__init__(str(self.root), mode)
        if self.root.exists() and not self.root.is_dir():
            raise FishflowError(f"store {self.root} is a file, not a store folder: give --store a folder (new or "
                                "a fishflow store)")
        if mode in ("a", "e") and not (self.root / "objects").is_dir():
            raise FishflowError(f"no fishflow store at {self.root}: run 'fishflow run' first (or give --store)")
        if mode in ("r", "e"):
            return
        try:
            for sub in SUBFOLDERS:
                (self.root / sub).mkdir(parents=True, exist_ok=True)
                probe = self.root / sub / f".probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
                probe.write_text("ok")
                probe.unlink()
        except OSError as e:
            where = f" ({e.filename})" if e.filename else ""
            raise FishflowError(f"store {self.root} is not writable: {e.strerror}{where}") from None

    # -- objects
    def object_path(self, task_id, key) -> Path:
        p = self.root / "objects" / _safe(task_id, "task id") / _check_key(key)
        if self.root not in p.resolve().parents:
            raise FishflowError(f"store key {task_id}/{key} escapes the store {self.root} (a symbolic link "
                                f"out of it; 'fishflow run' removes such links from objects/, never their targets)")
        return p

    def where(self, task_id, key) -> str:
        """Where the output of ``task_id`` at ``key`` lives, for a message."""
        return str(self.object_path(task_id, key))

    def committed(self, task_id, key) -> Committed | None:
        """The committed output, or None: never committed, taken out by gc, or damaged (files missing, an
        unreadable marker: :meth:`damage` says why). A store opened to write sets a damaged output
        aside in ``quarantine/``, so that the run recomputes it; commands that only read leave it."""
        p = self.object_path(task_id, key)
        for _ in range(2):  # twice: gc may take an object out, and a run commit it anew, while it is checked
            try:
                c = Committed(p)
                why = c.missing()
            except FileNotFoundError:  # never committed, or just taken out by gc
                return None
            except Damaged as e:
                why = str(e)
            if why is None:
                return c
        if not os.path.lexists(p):
            return None  # taken out (by gc) while it was being checked: absent, not damaged
        self._damaged[task_id, key] = why
        if self.mode in ("w", "a"):
            self._quarantine(task_id, key, p)
        return None

    def _quarantine(self, task_id, key, p: Path):
        """Move a damaged object out of ``objects/`` into ``quarantine/`` (atomically: a reader finds it
        whole or absent), where gc removes it."""
        dest = self.root / "quarantine" / f"{task_id}-{key}-{uuid.uuid4().hex[:8]}"
        try:
            dest.parent.mkdir(exist_ok=True)
            os.rename(p, dest)
        except FileNotFoundError:
            pass  # another run set it aside first

    def staging(self, task_id, key) -> Staging:
        return Staging(self, _safe(task_id, "task id"), _check_key(key))

    def clean_staging(self, keys=None) -> list[str]:
        """Remove staging folders of runs that are no longer alive, and uncommitted objects.

        ``keys`` (``(task_id, key)`` pairs) is accepted for the URL store's sake; the local
        staging folder is one listing, so all of it is checked.

        A run is gone when its process on this host is dead, or, for a run on another host sharing
        the store, when its heartbeat (the owner file, rewritten every ``HEARTBEAT`` s) is older
        than ``STALE_AFTER`` s."""
        removed = []
        host = socket.gethostname()
        for e in self._entries("staging"):
            p = Path(e.path)
            if e.is_symlink():  # never a staging folder: the link goes, never what it points to
                self._remove_tree(p)
                removed.append(p.name)
                continue
            if not e.is_dir(follow_symlinks=False):
                continue
            try:
                owner = json.loads((p / OWNER).read_text())
            except (OSError, ValueError):
                # a staging folder has its owner from its first moment on (Staging): one without is
                # debris (a late worker write after an abort, a gc that died); only one still being
                # born (.<name>.new) may be ownerless this instant, and is judged by its age
                owner = None
                if e.name.startswith(".") and time.time() - e.stat(follow_symlinks=False).st_mtime < 3600:
                    continue
            if not isinstance(owner, dict) or _is_dead(owner, host):
                self._remove_tree(p)
                removed.append(p.name)
        for tdir in self._entries("objects"):
            if tdir.is_symlink():
                self._remove_tree(Path(tdir.path))
                removed.append(f"{tdir.name} (a symbolic link; what it points to is left alone)")
                continue
            for e in self._entries(f"objects/{tdir.name}") if tdir.is_dir(follow_symlinks=False) else ():
                p = Path(e.path)
                if e.is_symlink():
                    self._remove_tree(p)
                    removed.append(f"{tdir.name}/{e.name} (a symbolic link; what it points to is left alone)")
                elif not os.path.lexists(p / MARKER):
                    self._delete(p)
                    removed.append(f"{tdir.name}/{e.name}")
        return removed

    # -- deleting, only ever inside the store
    def _inside(self, path) -> bool:
        """Whether ``path``, its last part not followed if a link, lies in the store (every folder above
        it resolved)."""
        parent = os.path.realpath(os.path.dirname(os.path.abspath(path)))
        return parent == str(self.root) or parent.startswith(str(self.root) + os.sep)

    def _entries(self, rel: str) -> list:
        """The entries (``os.DirEntry``, name order) of the store's folder ``rel``, which must be a real
        folder inside the store (FishflowError otherwise: a link out of the store is never walked)."""
        folder = self.root / rel
        real = os.path.realpath(folder)
        if real != str(folder):
            raise FishflowError(f"{folder} leads out of the store {self.root} (to {real}): fishflow deletes only "
                                f"inside the store; remove that link by hand")
        try:
            with os.scandir(folder) as it:
                return sorted(it, key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            return []

    def _remove_tree(self, p: Path):
        """Delete ``p``: a link itself (never what it points to), or a folder and everything in it
        (links inside it removed as links: ``shutil.rmtree`` does not follow them); refused (nothing
        deleted) unless ``p`` lies in the store."""
        if not self._inside(p):
            raise FishflowError(f"refusing to delete {p}: it is not inside the store {self.root}")
        if os.path.islink(p) or os.path.isfile(p):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(p)
            return
        shutil.rmtree(p, ignore_errors=True)

    # -- refs: what each flow task last ran with
    def write_ref(self, task_id, info: dict):
        p = self.root / "refs" / f"{_safe(task_id, 'task id')}.json"
        tmp = p.with_suffix(f".tmp{os.getpid()}-{uuid.uuid4().hex[:6]}")
        tmp.write_text(_dumps(info))
        os.replace(tmp, p)
        self._bad_refs.discard(task_id)

    def read_ref(self, task_id) -> dict | None:
        """What the last run of ``task_id`` used, or None: none recorded, or a ref that cannot be read
        (truncated; :meth:`ref_damaged` then says so, and gc keeps every object of that task)."""
        p = self.root / "refs" / f"{_safe(task_id, 'task id')}.json"
        try:
            ref = json.loads(p.read_text())
        except FileNotFoundError:
            return None
        except (ValueError, IsADirectoryError):
            ref = None
        if not isinstance(ref, dict):
            self._bad_refs.add(task_id)
            return None
        return ref

    # -- small files beside the objects (sweep tables): written whole, atomically
    def put_text(self, rel: str, text: str) -> str:
        """Write ``text`` to ``<root>/<rel>`` (``rel`` like ``sweeps/<id>.csv``); returns where it went."""
        p = self._rel(rel)
        tmp = p.with_name(f".{p.name}.tmp{uuid.uuid4().hex[:6]}")
        tmp.write_text(text)
        os.replace(tmp, p)
        return str(p)

    def put_file(self, local: str, rel: str) -> str:
        p = self._rel(rel)
        shutil.copyfile(local, p)
        return str(p)

    def _rel(self, rel: str) -> Path:
        return self.root / _check_rel(rel)

    def file_location(self, rel: str) -> str:
        """Where ``runs/<name>`` or ``sweeps/<name>`` lives (a path here, a URL in a remote store)."""
        return str(self._rel(rel))

    def has_file(self, rel: str) -> bool:
        """Whether ``rel`` is there; a name the store could not hold is simply not there."""
        return _valid_rel(rel) and self._rel(rel).is_file()

    def read_text(self, rel: str) -> str:
        return self._rel(rel).read_text()

    # -- HTML reports: built in a local folder, which for this store is their home
    @contextlib.contextmanager
    def report_dir(self, name: str):
        """A fresh local folder for the report ``reports/<name>/``; in place for a local store."""
        out = self.root / "reports" / _check_report(name)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        yield out

    def report_page(self, name: str):
        return self.root / "reports" / _check_report(name) / "index.html"

    # -- run records
