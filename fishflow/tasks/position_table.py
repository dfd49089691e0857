"""Task ``position_table``: the video loop position table (paper section 4.2, Fig. 7)."""
from __future__ import annotations

import numpy as np

from ..core import loops as lp, plots
from ..engine.registry import task


@task("position_table", inputs=("loops", "motion"), outputs={"table": "table", "plot": "png"},
      sections=("loops",))
def position_table(ctx):
    """The video loop position table (Fig. 7): quadrant of the later position relative to the earlier."""
    p = ctx.params["loops"]
    motion = ctx.input("motion")
    table = lp.position_table(ctx.input("loops"), motion["x"], motion["y"], valid=np.asarray(motion["valid"]),
                              max_frames=p.table_max_frames, heading=np.asarray(motion["heading_deg"], float))
    ctx.out.write_table("table", table)
    counts = np.bincount(np.asarray(table["quadrant"], np.int64), minlength=5)[1:]
    for q in range(4):
        ctx.metric(f"quadrant_{q + 1}", int(counts[q]))
    ctx.metric("quadrants_covered", int((counts > 0).sum()))
    ctx.out.write_bytes("plot", plots.arrows_png(table["dx"], table["dy"],
                                                 title="Position table displacements (Fig. 7)"))
