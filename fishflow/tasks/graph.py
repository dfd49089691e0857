"""Task ``graph``: the transition graph, cut to its largest strongly connected video component."""
from __future__ import annotations

from ..core import graph as gr
from ..engine.registry import task


@task("graph", inputs=("motion", "loops", "gateways", "db_table"), outputs={"graph": "arrays", "report": "json"},
      sections=("graph",))
def graph(ctx):
    """The networkx transition graph, cut to the largest strongly connected video component."""
    p = ctx.params["graph"]
    G = gr.build_graph(ctx.input("motion"), ctx.input("loops"), ctx.input("gateways"), ctx.input("db_table"),
                       play_cost=p.play_cost, jump_cost=p.jump_cost)
    kept, report = gr.largest_scc(G)
    if report["n_video_kept"] < 2:
        ctx.note("no two frames of the video are joined by loops (the strongly connected part has "
                 f"{report['n_video_kept']}): the animation plays in the neural-network mode only; a larger "
                 "loops.threshold_factor finds more loops")
        kept = G.subgraph([n for n, k in G.nodes(data="kind") if k == "db"]).copy()
        report["n_video_kept"] = 0
    ctx.out.write_arrays("graph", gr.to_arrays(kept))
    ctx.out.write_json("report", report)
    ctx.metric("video_nodes_kept", report["n_video_kept"])
    ctx.metric("video_nodes_cut", report["n_video"] - report["n_video_kept"])
    ctx.metric("loops_cut", len(report["cut_loops"]))
    ctx.metric("edges", kept.number_of_edges())
