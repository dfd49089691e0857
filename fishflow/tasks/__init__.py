"""Registered tasks: thin adapters that lift the pure stages onto dask over the store, one module per task
(``aquarium`` holds the tank's two, ``aquarium`` and ``tank_render``); ``one_pass`` is the fusion of ``source``,
``background`` and ``segment``; ``chunks`` and ``world`` hold what several tasks share.

Importing this package registers every task a flow file may name.
"""
from . import (aquarium, background, distance_map, features, gateways, graph, loops, nn_play,  # noqa: F401
               one_pass, plan, position_table, posture, render, segment, source, sprites, synth_db, track,
               train_model)
