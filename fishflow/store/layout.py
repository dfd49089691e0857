"""The store's layout on disk: folder and file names, name checks, JSON, compression."""
from __future__ import annotations

import json
import re
from pathlib import Path

import fsspec.config  # zarr imports fsspec anyway
import numpy as np
from zarr.codecs import BloscCodec

from ..errors import FishflowError

MARKER = "_fishflow.json"
OWNER = "_owner.json"
SUBFOLDERS = ("objects", "staging", "quarantine", "refs", "runs", "sweeps", "gc", "readers")
FIRST = "_first.json"  # in a URL store's key folder: which attempt committed first
_ATTEMPT = re.compile(r"^[0-9a-f]{16}-[0-9a-f]{8}$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_KEY = re.compile(r"^[0-9a-f]{8,64}$")
# lz4 at level 1. Measured on this project's arrays: byte shuffle encodes labels and masks 2-4x faster
# than bit shuffle at the same ratio, but float arrays 3x slower, so floats keep bit shuffle. Items of one
# or two bytes (masks, frames, blob labels) skip the shuffle: a segment run's uint16 labels, mostly zeros,
# wrote at 0.19-0.25 ms per 640x480 frame without it against 0.32-0.34 with it, read at 0.27-0.32 against
# 0.34-0.35, at the same size (105 against 103 kB per 32 frames); wider integers (table columns) keep it.
_COMPRESS_FLOAT = BloscCodec(cname="lz4", clevel=1, shuffle="bitshuffle")
_COMPRESS_NARROW = BloscCodec(cname="lz4", clevel=1, shuffle="noshuffle")
_COMPRESS_OTHER = BloscCodec(cname="lz4", clevel=1, shuffle="shuffle")
# Every chunk is written, empty or not: zarr's emptiness check cost 5-12x the write itself (measured), and
# completeness never rests on chunk counts anyway (the marker says what finished).
_ARRAY_CONFIG = {"write_empty_chunks": True}

# s3fs asks for an object's size (a HEAD) before every whole-object read, to split reads bigger than its
# block size (50 MiB) over max_concurrency ranged GETs: for a store's objects (metadata, table columns,
# chunks of a few MB) that doubled the requests. One GET each: a 64-frame flow to S3 (moto) made 670
# requests instead of 1046 and took 4.7-4.9 s instead of 6.8 s. An fsspec config of the user's (FSSPEC_S3
# or fsspec's config files) that sets max_concurrency wins; this module runs in every worker too. The
# setting is s3fs's, for the whole process: a file over 50 MiB that s3fs uploads or downloads whole (an
# mp4 that local_output uploads, say) also goes one part at a time.
fsspec.config.conf.setdefault("s3", {}).setdefault("max_concurrency", 1)


def _compressor(dtype):
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return _COMPRESS_FLOAT
    return _COMPRESS_NARROW if dtype.itemsize <= 2 else _COMPRESS_OTHER


def _safe(name: str, what="name") -> str:
    if not _NAME.fullmatch(str(name)):
        raise FishflowError(f"invalid store {what} {name!r}: use letters, digits and '_'")
    return name


# run ids, report and sweep names, file names under runs/ and sweeps/: never '/', never a leading '.'
_FILE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def _valid_rel(rel: str) -> bool:
    sub, _, name = str(rel).partition("/")
    return sub in ("runs", "sweeps", "gc", "readers") and bool(_FILE_NAME.fullmatch(name))


def _check_rel(rel: str) -> str:
    """A file beside the objects: ``runs/``, ``sweeps/``, ``gc/`` or ``readers/<name>``, never a path out
    of the store."""
    if not _valid_rel(rel):
        raise FishflowError(f"invalid store file {rel!r}: use runs/, sweeps/, gc/ or readers/<name>")
    return rel


def _check_report(name: str) -> str:
    if not _FILE_NAME.fullmatch(str(name)):
        raise FishflowError(f"invalid report name {name!r}: use letters, digits, '_', '-' and '.'")
    return name


def _check_key(key: str) -> str:
    if not _KEY.fullmatch(str(key)):
        raise FishflowError(f"invalid store key {key!r}")
    return key


def _dumps(obj) -> str:
    """A store's JSON files (markers, refs, run records): indented, numpy values made plain."""
    return json.dumps(obj, indent=1, default=_jsonable)


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


