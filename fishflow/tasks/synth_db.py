"""Task ``synth_db``: the synthetic fish database at 24 orientations (paper section 3.3)."""
from __future__ import annotations

from ..core import synthdb
from ..engine.registry import task
from ..errors import FishflowError
from ..store import open_array


def _build_db(rgba_loc, motion, frames, min_per_cell):
    return synthdb.build_db(open_array(rgba_loc, "r"), motion, frames, min_per_cell=min_per_cell)


@task("synth_db", inputs=("rgba", "motion"), outputs={"rgba": "frames", "table": "table", "sheet": "png"},
      sections=("synth_db",))
def synth_db(ctx):
    """Source images straight / left / right, rotated to all 24 orientations (section 3.3)."""
    p = ctx.params["synth_db"]
    motion = ctx.input("motion")
    frames = synthdb.select_sources(motion, per_cell=p.per_cell)
    (db, table), = ctx.compute([ctx.delayed(_build_db, ctx.input_location("rgba"), motion, frames,
                                            p.min_per_cell, part="rotate")], progress=False)
    if not len(db):
        raise FishflowError("no measurable fish frame to build the synthetic fish database from")
    ctx.out.write_array("rgba", db, chunks=(min(len(db), 64), *db.shape[1:]), kind="frames")
    ctx.out.write_table("table", table)
    ctx.out.write_bytes("sheet", synthdb.contact_sheet_png(db, table))
    cells = {(b, m) for b, m in zip(table["orientation_bin"], table["mode"])}
    modes = sorted(set(int(m) for m in table["mode"]))
    ctx.metric("images", len(db))
    ctx.metric("modes", len(modes))
    ctx.metric("orientation_coverage", len(cells) / (24 * len(modes)))
