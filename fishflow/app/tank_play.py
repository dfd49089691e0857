"""The live player's tank: the few calls the player makes of :class:`fishflow.core.aquarium.Tank`.

A viewer of a tank gets its own :class:`TankShow` (its own fish, starts and goals), as a viewer of one fish
gets its own planner. Everything the player knows of the tank goes through this adapter: playing one frame
of every fish, handing a goal to the nearest fish or to all, a feed, and the goals still open; so a change
of the tank's planner leaves the server and the page alone.
"""
from __future__ import annotations

import numpy as np

__all__ = ["TankShow"]


class TankShow:
    """One viewer's tank.

    Parameters
    ----------
    tank : fishflow.core.aquarium.Tank
        Its fish placed at their starts.
    prefixes : list of str
        Per fish, the prefix of its sprite names (its source's, e.g. ``"0/"``): two sources both have a
        ``"v:12"``, the page tells them apart by the prefix.
    feed_k : int
        Fish a feed draws.
    """

    def __init__(self, tank, prefixes, *, feed_k=3):
        self.tank, self.prefixes, self.feed_k = tank, list(prefixes), int(feed_k)
        if len(self.prefixes) != len(tank.fish):
            raise ValueError(f"{len(self.prefixes)} sprite prefixes for {len(tank.fish)} fish")
        self.open = []  # ids of the goals handed out and not reached yet, in the order given

    @property
    def n_fish(self):
        return len(self.tank.fish)

    def give(self, xy, to):
        """Hand the goal ``xy`` to the nearest fish (``to="nearest"``) or to every fish (``"all"``)."""
        self.open += self.tank.give(np.asarray(xy, float), to=to)

    def feed(self, xy):
        """Draw the ``feed_k`` fish nearest to ``xy`` toward it."""
        self.open += self.tank.feed(np.asarray(xy, float), min(self.feed_k, self.n_fish))

    def goals(self):
        """The open goals as ``[x, y, fish]``."""
        return [[float(self.tank.goals[g]["xy"][0]), float(self.tank.goals[g]["xy"][1]),
                 int(self.tank.goals[g]["fish"])] for g in self.open]

    def step(self):
        """One frame of every fish, fish 0 first (the bottom of the depth order): ``(rows, changed)``, a row
        ``[node, mode, x, y, heading_deg, rotation_deg, seam]`` per fish, and whether a goal was reached."""
        rows = self.tank.step()
        out = [[self.prefixes[k] + str(r["node"]), str(r["mode"]), float(r["x"]), float(r["y"]),
                float(r["heading_deg"]), float(r.get("rotation_deg", 0.0)), bool(r["seam"])]
               for k, r in enumerate(rows)]
        still = [g for g in self.open if self.tank.goals[g]["reached"] is None]
        changed = len(still) != len(self.open)
        self.open = still
        return out, changed
