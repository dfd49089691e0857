"""Registered tasks: thin adapters that lift the pure stages onto dask over the store.

Importing this package registers every task a flow file may name.
"""
from . import aquarium, ingest, loops, model, motion, play, segment  # noqa: F401  (registration side effects)

__all__ = ["ingest", "loops", "model", "motion", "play", "segment"]
