"""Goal-directed hybrid play: video loops where they serve, the neural network where not.

The fish lives at a world position (x right, y down, pixels) with a heading. In video mode it plays
library rows along the play graph (:mod:`fishflow.graph`): every step moves it by its source
displacement to the next frame, and a jump (a loop, or a jump to another run of the library) shows the
row that stands in for that next frame. With rotation-invariant transitions a jump may also turn what
follows: the sprite is drawn turned by the accumulated rotation, and the source displacements after the
jump are turned with it, so the planner reasons in the fish's own frame (motion matching) and the fish
can head anywhere. At each decision point the planner looks at the quadrant of the goal seen from the
fish (paper Fig. 7) and searches the graph (Dijkstra, cost-bounded) for a segment whose displacement,
turned into the fish's current frame, carries it into that quadrant. When no segment serves, the fish
switches to the neural-network mode through a gateway and switches back when a gateway offers a
segment heading the right way (section 4.3, Fig. 12).

- :mod:`.index`: :class:`PlayIndex`, the graph as arrays (frozen; one per run, shared by viewers);
- :mod:`.search`: :class:`Search`, cost-bounded search and the scoring of candidate segments;
- :mod:`.state`: :class:`HybridPlanner`, one fish's play, frame by frame.
"""
from .index import PlayIndex, turn_vectors
from .search import MEETS, Search
from .state import PLAY_COLUMNS, HybridPlanner

__all__ = ["HybridPlanner", "PlayIndex", "Search", "MEETS", "PLAY_COLUMNS", "turn_vectors"]
