"""The run report and the sweep report: built from a small store written exactly as the engine writes it,
checked as HTML and in headless Chromium (no console errors, every image decodes, no empty figure)."""
import html
import io
import json
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from conftest import headless_chromium
from fishflow.errors import FishflowError
from fishflow.engine.flow import Flow, FlowTask
from fishflow.app import dagdraw
from fishflow.app.report import build_report, build_sweep_report
from fishflow.store import Store

RUN = "20260101-000000-1-abcd"


def _png(kind: int) -> bytes:
    fig = Figure(figsize=(3, 2), dpi=60)
    ax = fig.add_subplot()
    x = np.linspace(0, 6, 50)
    ax.plot(x, np.sin(x * (kind + 1)))
    ax.set_title(f"figure {kind}")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _gif() -> bytes:
    frames = []
    for t in range(6):
        a = np.full((40, 60, 3), 230, np.uint8)
        a[15:25, 5 + 8 * t:15 + 8 * t] = (40, 40, 40)  # a dark "fish" swimming right
        frames.append(Image.fromarray(a))
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=100, loop=0)
    return buf.getvalue()


def _flow():
    t = lambda tid, ups, outs: FlowTask(tid, tid, {u: f"{u}.x" for u in ups}, (), tuple(outs))  # noqa: E731
    return Flow("flows/test.yaml", {
        "source": t("source", [], ["frames"]),
        "posture": t("posture", ["source"], ["motion", "plot_area", "plot_mode"]),
        "position_table": t("position_table", ["posture"], ["table", "plot"]),
        "render": t("render", ["position_table"], ["anim", "still"]),
        "plan": t("plan", ["posture"], ["play", "plot"]),
    })


def _commit(store, tid, key, write, metrics):
    st = store.staging(tid, key)
    write(st)
    st.commit({"metrics": metrics, "seconds": 1.0})


@pytest.fixture
def run(tmp_path):
    """A store with four committed tasks and one that did not run, and the run's record."""
    store = Store(tmp_path / "store")
    n = 30
    pos = {"from": np.arange(n) + 10, "to": np.arange(n), "quadrant": np.arange(n) % 4 + 1,
           "dx": np.linspace(-5, 5, n), "dy": np.linspace(3, -3, n)}
    _commit(store, "source", "a" * 24, lambda s: s.write_array("frames", np.zeros((4, 8, 8, 3), np.uint8),
                                                                kind="frames"), {})
    _commit(store, "posture", "b" * 24, lambda s: (s.write_table("motion", {"frame": np.arange(4)}),
                                                   s.write_bytes("plot_area", _png(0), kind="png"),
                                                   s.write_bytes("plot_mode", _png(1), kind="png")),
            {"valid_fraction": 0.9})
    _commit(store, "position_table", "c" * 24, lambda s: (s.write_table("table", pos),
                                                          s.write_bytes("plot", _png(2), kind="png")),
            {"loops": 30.0})
    _commit(store, "render", "d" * 24, lambda s: (s.write_bytes("anim", _gif(), kind="gif"),
                                                  s.write_bytes("still", _png(3), kind="png")), {})
    dask = store.run_path(RUN, "-dask-report.html")
    dask.write_text("<html><body>dask report</body></html>")
    tasks = [("source", "a", "ran", 1.25, "new"), ("posture", "b", "cached", 0.0, None),
             ("position_table", "c", "ran", 2.5, "input <script>alert(1)</script> changed"),
             ("render", "d", "ran", 0.5, "new"), ("plan", "e", "not run", 0.0, None)]
    record = {"run": RUN, "command": "run", "flow": "flows/test.yaml", "params_files": ["params.yaml"],
              "overrides": ["segment.threshold=25"], "started": 1767225600.0, "seconds": 4.5, "status": "ok",
              "params": {"segment": {"threshold": 25, "polarity": "<b>dark</b>"}, "track": {"gate_px": 30.0}},
              "tasks": [{"id": i, "key": k * 24, "status": s, "seconds": sec, "reason": why,
                         "metrics": store.committed(i, k * 24).meta["metrics"] if s != "not run" else {}}
                        for i, k, s, sec, why in tasks],
              "dask_report": f"runs/{RUN}-dask-report.html"}  # relative to the store, as the run writes it
    store.write_run(RUN, record)
    return store, record


class _Page(HTMLParser):
    """The parts of a page the tests look at: image sources, captions, links, table rows per table."""

    def __init__(self):
        super().__init__()
        self.imgs, self.videos, self.links, self.captions, self.tables = [], [], [], [], []
        self._cap, self._cell = None, False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a["src"])
        elif tag == "video":
            self.videos.append(a["src"])
        elif tag == "a":
            self.links.append(a["href"])
        elif tag == "figcaption":
            self._cap = ""
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self.tables[-1][-1].append("")
            self._cell = True

    def handle_endtag(self, tag):
        if tag == "figcaption":
            self.captions.append(self._cap.strip())
            self._cap = None
        elif tag in ("td", "th"):
            self._cell = False

    def handle_data(self, data):
        if self._cap is not None:
            self._cap += data
        elif self._cell:
            self.tables[-1][-1][-1] += data


def _parse(path):
    p = _Page()
    p.feed(path.read_text())
    return p


def _table_with(page, header):
    return next(t for t in page.tables if t and t[0][:len(header)] == list(header))


def test_report_holds_every_figure_table_and_missing_piece(run):
    store, record = run
    path = build_report(store, record, _flow())
    assert path == store.root / "reports" / RUN / "index.html"
    page = _parse(path)
    expected = {"posture_plot_area.png": ("posture", "plot_area"),
                "posture_plot_mode.png": ("posture", "plot_mode"),
                "position_table_plot.png": ("position_table", "plot"), "render_still.png": ("render", "still"),
                "render_anim.gif": ("render", "anim")}
    assert sorted(page.imgs) == sorted(["dag.svg", *expected])
    for src, (tid, name) in expected.items():
        key = next(t["key"] for t in record["tasks"] if t["id"] == tid)
        assert (path.parent / src).read_bytes() == store.committed(tid, key).bytes(name)
    assert page.captions == ["Fig. 4a motion area posture.plot_area", "Fig. 4b swimming mode posture.plot_mode",
                             "Fig. 7 position table displacements position_table.plot", "render.still render.still",
                             "render.anim render.anim"]
    text = path.read_text()
    assert "Task &#x27;plan&#x27; has not run (status: not run); its outputs, Fig. 12 hybrid play," in text

    pos = _table_with(page, ["from", "to", "quadrant", "dx", "dy"])
    assert len(pos) == 1 + 20 and "First 20 of 30 rows." in text and "Each transition endpoint and the next one" in text
    assert pos[1] == ["10", "0", "1", "-5", "3"] and pos[20][:3] == ["29", "19", "4"]
    metrics = _table_with(page, ["task", "metric", "value", "meaning", "unit"])
    assert [r[:3] for r in metrics[1:]] == [["posture", "valid_fraction", "0.9"], ["position_table", "loops", "30"]]
    assert metrics[1][3].startswith("library rows measurable") and metrics[1][4] == "fraction"
    assert metrics[2][3:] == ["", ""]  # a metric no task of fishflow publishes
    tasks = _table_with(page, ["task", "status", "seconds"])
    assert [r[:3] for r in tasks[1:]] == [["source", "ran", "1.25"], ["posture", "cached", "0"],
                                         ["position_table", "ran", "2.5"], ["render", "ran", "0.5"],
                                         ["plan", "not run", "0"]]
    params = _table_with(page, ["parameter", "value", "overridden"])
    assert ["segment.threshold", "25", "yes"] in params and ["track.gate_px", "30.0", ""] in params

    dask = next(h for h in page.links if h.endswith("-dask-report.html"))
    assert (path.parent / dask).resolve() == Path(store.run_path(RUN, "-dask-report.html")).resolve()
    # data is escaped: the reason and the parameter value appear as text, never as markup
    assert "<script>" not in text and "<b>dark" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text and "&lt;b&gt;dark&lt;/b&gt;" in text


def _svg_texts(svg: str) -> list[str]:
    return [html.unescape(t).replace("\xa0", " ").strip() for t in re.findall(r"<text[^>]*>([^<]*)</text>", svg)]


def test_a_copied_store_keeps_its_dask_link(run, tmp_path):
    """The record names the dask report by its path in the store it ran on; a copy of that store (the
    original gone) still links its own copy, relatively."""
    store, record = run
    copy = tmp_path / "copied"
    shutil.copytree(store.root, copy)
    shutil.rmtree(store.root)
    page = build_report(Store(copy), record, _flow())
    dask = next(h for h in _parse(page).links if h.endswith("-dask-report.html"))
    assert not Path(dask).is_absolute() and (page.parent / dask).resolve() == copy / "runs" / Path(dask).name
    assert "not in this store" not in page.read_text()


def test_an_older_record_naming_the_dask_report_by_its_full_path_still_links_it(run):
    store, record = run
    record = dict(record, dask_report=str(store.run_path(RUN, "-dask-report.html")))
    page = build_report(store, record, _flow())
    dask = next(h for h in _parse(page).links if h.endswith("-dask-report.html"))
    assert not Path(dask).is_absolute() and (page.parent / dask).resolve() == store.run_path(RUN, "-dask-report.html")


@pytest.mark.parametrize("value, shown", [(1.042e4, "10,420"), (float("nan"), "none"),
                                          (0.9, "0.9"), (1.25, "1.25"), (3.7376496, "3.738"), (0.0123456, "0.01235"),
                                          (2844, "2,844"), (0.0, "0"), (1e-5, "1.000e-05"), (-0.0663, "-0.0663"),
                                          (float("inf"), "infinite"), (True, "True")])
def test_numbers_are_shown_for_people(value, shown):
    from fishflow.app.report import _num

    assert _num(value) == shown


def test_the_same_map_is_shown_once(run):
    """Each map once (Fig. 5a, 5b, and 5c the filtered map with the loops), the captions carrying the figures'
    numbers."""
    store, record = run
    for key, tid, names in (("1" * 24, "distance_map", ("png_full", "png_gated")),
                            ("2" * 24, "loops", ("plot_map",))):
        _commit(store, tid, key, lambda s, names=names: [s.write_bytes(n, _png(k), kind="png")
                                                          for k, n in enumerate(names)], {})
        record["tasks"].append({"id": tid, "key": key, "status": "ran", "seconds": 1.0, "metrics": {}})
    flow = _flow()
    flow.tasks["distance_map"] = FlowTask("distance_map", "distance_map", {}, (), ("png_full", "png_gated"))
    flow.tasks["loops"] = FlowTask("loops", "loops", {}, (), ("plot_map",))
    page = _parse(build_report(store, record, flow))
    maps = [c for c in page.captions if "map" in c]
    assert maps == ["Fig. 5a distance map D, Eq. 5 (darker: more alike) distance_map.png_full",
                    "Fig. 5b gated map, Eq. 6 (white: pairs the gate skips) distance_map.png_gated",
                    "Fig. 5c filtered map with the loops kept (red circles) loops.plot_map"], maps
    assert page.imgs.count("distance_map_full.png") == 1 and "loops_plot_map.png" in page.imgs


def test_every_metric_of_a_run_has_a_meaning_and_a_unit(synthetic_store):
    """Each metric the default flow's tasks publish on the synthetic clip is explained in the report."""
    from fishflow.app.report import METRICS

    records = [json.loads(p.read_text()) for p in (synthetic_store / "runs").glob("*.json")]
    published = {m for r in records for t in r.get("tasks", []) for m in (t.get("metrics") or {})}
    missing = sorted(published - set(METRICS))
    print(f"\n{len(published)} metrics published, {len(missing)} without a meaning and unit")
    assert len(published) > 60 and missing == []
    assert all(meaning and unit for meaning, unit in METRICS.values())


@pytest.mark.parametrize("dot", [True, False], ids=["graphviz", "matplotlib"])
def test_dag_shows_each_task_status_and_time(run, dot, monkeypatch):
    """Graphviz's dot draws the DAG where it is installed; without it, matplotlib's layers do."""
    from fishflow.app import report

    if dot and dagdraw.dot_program() is None:
        pytest.skip("graphviz's dot is not installed (apt-get install graphviz)")
    if not dot:
        monkeypatch.setattr(report.dagdraw, "dot_program", lambda: None)
    store, record = run
    svg = (build_report(store, record, _flow()).parent / "dag.svg").read_text()
    texts = _svg_texts(svg)
    for line in ("source", "ran  1.2 s", "posture", "cached  0.0 s", "ran  2.5 s", "plan", "not run"):
        assert line in texts, (line, texts)
    ran = svg.count('fill="#8fd18f"') if dot else svg.count("fill: #8fd18f")
    assert ran >= 3 + 1  # three ran boxes and the legend


def _bezier_points(ctrl, n=24):
    """Points along a dot edge: its control points are cubic Bezier pieces end to end."""
    out = []
    for k in range(0, len(ctrl) - 3, 3):
        p0, p1, p2, p3 = (np.array(ctrl[k + i]) for i in range(4))
        for t in np.linspace(0, 1, n):
            out.append((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3)
    return out


def test_the_flows_dag_has_no_edge_through_a_task_box():
    """The default flow as the report draws it: no edge passes through the box (and so the label) of a
    task other than its two ends."""
    if dagdraw.dot_program() is None:
        pytest.skip("graphviz's dot is not installed (apt-get install graphviz)")
    import fishflow.tasks  # noqa: F401  (registers the tasks the flow names)
    from fishflow.app.setup import DEFAULTS
    from fishflow.engine.flow import load_flow

    g = load_flow(DEFAULTS / "fish.yaml").graph()
    nodes, edges = dagdraw.plain_layout(dagdraw.dot_source(g, {n: f"{n}\nran  12.3 s" for n in g}, {}))
    assert len(edges) == g.number_of_edges() > 20 and set(nodes) == set(g)
    through = []
    for tail, head, ctrl in edges:
        for name, (x, y, w, h) in nodes.items():
            if name not in (tail, head) and any(abs(px - x) < w / 2 and abs(py - y) < h / 2
                                                for px, py in _bezier_points(ctrl)):
                through.append((tail, head, name))
    print(f"\nthe flow's DAG by dot: {len(nodes)} tasks, {len(edges)} edges, {len(through)} through a box")
    assert through == []


def test_report_says_plainly_what_is_missing(tmp_path):
    store = Store(tmp_path / "store")
    record = {"run": "r1", "status": "failed", "error": "FishflowError: <boom>", "params": {},
              "tasks": [{"id": "position_table", "key": "f" * 24, "status": "not run", "seconds": 0.0,
                         "reason": None, "metrics": {}}]}
    page = build_report(store, record).read_text()
    for said in ("No task of this run produced a figure.", "Position table (loops by quadrant of displacement): "
                 "task &#x27;position_table&#x27; has not run (status: not run).",
                 "No task of this run rendered an animation", "No task of this run reported metrics.",
                 "The run record holds no parameters.", "No dask performance report",
                 "FishflowError: &lt;boom&gt;"):
        assert said in page, said
    assert "<img src=\"dag.svg\"" in page and page.count("<img") == 1
    record["dask_report"] = str(tmp_path / "gone.html")
    assert "gone.html, but it is not in this store&#x27;s runs/ folder" in build_report(store, record).read_text()
    with pytest.raises(FishflowError, match="invalid report name '../x'"):
        build_report(store, dict(record, run="../x"))


def _sweep(store):
    sweep = {"sweep": "s1", "axes": ["segment.threshold"],
             "rows": [{"segment.threshold": t, "segment.frames_with_fish": f, "track.valid": v}
                      for t, f, v in [(30, 0.8, 0.7), (20, 1.0, 0.9), (25, 0.95, 0.85)]]}
    (store.root / "sweeps" / "s1.json").write_text(json.dumps(sweep))
    (store.root / "sweeps" / "s1.csv").write_text("segment.threshold,...\n")
    return sweep


def test_sweep_report_has_one_plot_per_metric(tmp_path):
    store = Store(tmp_path / "store")
    _sweep(store)
    path = build_sweep_report(store, "s1")
    page = _parse(path)
    assert page.imgs == ["metric-0.png", "metric-1.png"]
    assert page.captions == ["segment.frames_with_fish", "track.valid"]
    for src in page.imgs:
        img = np.asarray(Image.open(path.parent / src).convert("L"))
        assert img.shape == (320, 420) and img.std() > 10
    table = _table_with(page, ["segment.threshold", "segment.frames_with_fish", "track.valid"])
    assert table[1:] == [["30", "0.8", "0.7"], ["20", "1", "0.9"], ["25", "0.95", "0.85"]]
    assert (path.parent / page.links[0]).resolve() == store.root / "sweeps" / "s1.csv"
    with pytest.raises(FishflowError, match="no sweep 'nope'"):
        build_sweep_report(store, "nope")


def test_sweep_report_over_two_axes_one_categorical(tmp_path):
    store = Store(tmp_path / "store")
    rows = [{"segment.polarity": p, "segment.threshold": t, "segment.blobs": t / 10 + (p == "dark")}
            for p in ("dark", "light") for t in (20, 30)]
    path = build_sweep_report(store, {"sweep": "s2", "axes": ["segment.polarity", "segment.threshold"],
                                      "rows": rows})
    page = _parse(path)
    assert page.imgs == ["metric-0.png"]
    assert Image.open(path.parent / "metric-0.png").size == (840, 320)  # one panel per swept parameter


def _tank_store(tmp_path):
    """A tank of two sources, as the aquarium flow stores it: source 0's two fish swim where its source fish
    swam (its positions, mapped onto the tank), source 1's two stay in the top-left corner although its
    source fish went everywhere."""
    store = Store(tmp_path / "store")
    rng = np.random.default_rng(0)
    W, H, T = 640, 480, 400

    def motion(x, y):
        n = len(x)
        return {"frame": np.arange(n), "x": x, "y": y, "valid": np.ones(n, bool), "length": np.full(n, 40.0),
                "displacement": np.full(n, 3.0), "turn_deg": np.zeros(n), "heading_deg": np.zeros(n)}

    a = motion(rng.uniform(100, 300, T), rng.uniform(100, 250, T))  # a fish that kept to one part of its clip
    b = motion(rng.uniform(0, W, T), rng.uniform(0, H, T))
    legal = (12.0, 12.0, W - 12.0, H - 12.0)  # aquarium.legal_margin 0.3 of a 40 px fish
    u, v = (a["x"] - a["x"].min()) / np.ptp(a["x"]), (a["y"] - a["y"].min()) / np.ptp(a["y"])
    ax, ay = legal[0] + u * (legal[2] - legal[0]), legal[1] + v * (legal[3] - legal[1])
    play = {"frame": np.repeat(np.arange(T), 4), "fish": np.tile(np.arange(4), T), "source": np.tile([0, 0, 1, 1], T)}
    xs, ys = np.empty((T, 4)), np.empty((T, 4))
    xs[:, 0], ys[:, 0], xs[:, 1], ys[:, 1] = ax, ay, ax[::-1], ay[::-1]
    xs[:, 2:], ys[:, 2:] = rng.uniform(20, 120, (T, 2)), rng.uniform(20, 100, (T, 2))
    play["x"], play["y"] = xs.ravel(), ys.ravel()
    goals = {"id": np.arange(2), "x": np.array([200.0, 400.0]), "y": np.array([150.0, 300.0]),
             "fish": np.array([0, 2]), "given": np.array([10, 50]), "reached": np.array([40, -1])}
    plate = np.full((H, W, 3), 200, np.uint8)
    commits = [("source", "a", lambda s: s.write_json("info", {"width": W, "height": H, "fps": 25.0})),
               ("koi_source", "b", lambda s: s.write_json("info", {"width": W, "height": H, "fps": 25.0})),
               ("background", "c", lambda s: s.write_array("plate", plate)),
               ("posture", "d", lambda s: s.write_table("motion", a)),
               ("koi_posture", "e", lambda s: s.write_table("motion", b)),
               ("aquarium", "f", lambda s: (s.write_table("play", play), s.write_table("goals", goals)))]
    for tid, k, write in commits:
        _commit(store, tid, k * 24, write, {})
    t = lambda tid, run, ins, outs: FlowTask(tid, run, ins, (), tuple(outs))  # noqa: E731
    flow = Flow("flows/aquarium.yaml", {
        "source": t("source", "source", {}, ["info"]), "koi_source": t("koi_source", "source", {}, ["info"]),
        "background": t("background", "background", {}, ["plate"]),
        "posture": t("posture", "posture", {}, ["motion"]), "koi_posture": t("koi_posture", "posture", {}, ["motion"]),
        "aquarium": t("aquarium", "aquarium", {"motion": ("posture.motion", "koi_posture.motion"),
                                                "info": ("source.info", "koi_source.info")}, ["play", "goals"]),
        "tank_render": t("tank_render", "tank_render", {"plate": "background.plate"}, ["mp4"])})
    record = {"run": RUN, "command": "run", "status": "ok", "started": 1767225600.0, "seconds": 1.0,
              "params": {"aquarium": {"legal_margin": 0.3}, "segment": {"roi": None}},
              "tasks": [{"id": tid, "key": k * 24, "status": "ran", "seconds": 1.0} for tid, k, _ in commits]}
    return store, record, flow


def test_a_run_with_a_tank_shows_its_paths_and_occupancy_against_the_sources(tmp_path):
    store, record, flow = _tank_store(tmp_path)
    path = build_report(store, record, flow)
    page = _parse(path)
    assert "tank_paths.png" in page.imgs and "tank_occupancy.png" in page.imgs
    for name in ("tank_paths.png", "tank_occupancy.png"):
        assert Image.open(path.parent / name).size[0] >= 1000  # drawn for the page's width, not shrunk into it
    paths = next(c for c in page.captions if "path in its own colour" in c)
    assert "4 fish; goals handed out: 2, reached: 1" in paths and "legal area." in paths
    occ = next(c for c in page.captions if "Where the fish spend their time" in c)
    shares = dict(re.findall(r"\((\w+)\): (\d\.\d\d)", occ.partition("Overlap")[2]))
    print(f"\noccupancy overlap with the source: {shares}")
    assert float(shares["posture"]) >= 0.8 > 0.3 >= float(shares["koi_posture"])


def test_a_tank_whose_sources_are_gone_says_so(tmp_path):
    store, record, flow = _tank_store(tmp_path)
    record["tasks"] = [t for t in record["tasks"] if t["id"] != "koi_posture"]
    text = build_report(store, record, flow).read_text()
    assert "The run has a tank, but its sources&#x27; motion tables" in text and "tank_paths.png" not in text


# ------------------------------------------------------------------ in the browser
@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with headless_chromium(tmp_path_factory.mktemp("chromium"), (1280, 900), logs=True) as driver:
        yield driver


def _open(driver, path):
    driver.get(path.as_uri())
    driver.execute_async_script("""const done = arguments[arguments.length - 1];
        Promise.all([...document.images].map(i => i.complete ? 0 : new Promise(r => i.onload = i.onerror = r)))
               .then(() => done());""")
    severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert severe == []
    imgs = driver.execute_script("return [...document.images].map(i => [i.getAttribute('src'), i.naturalWidth])")
    assert imgs and all(w > 0 for _, w in imgs), imgs
    figures = driver.execute_script("""return [...document.querySelectorAll('figure')].map(f => {
        const m = f.querySelector('img,video'); const r = m ? m.getBoundingClientRect() : {width: 0, height: 0};
        return [f.textContent.trim(), r.width, r.height];});""")
    assert all(w > 20 and h > 20 for _, w, h in figures), figures
    return imgs, figures


def test_reports_render_in_chromium(run, browser, tmp_path):
    store, record = run
    path = build_report(store, record, _flow())
    imgs, figures = _open(browser, path)
    assert len(imgs) == 6 and len(figures) == 5
    height = browser.execute_script("return document.documentElement.scrollHeight")
    browser.set_window_size(1280, min(int(height) + 200, 6000))
    browser.save_screenshot(str(tmp_path / "report_screenshot.png"))
    browser.set_window_size(1280, 900)

    _sweep(store)
    imgs, figures = _open(browser, build_sweep_report(store, "s1"))
    assert [s for s, _ in imgs] == ["metric-0.png", "metric-1.png"] and len(figures) == 2
    browser.save_screenshot(str(tmp_path / "sweep_report_screenshot.png"))


def test_the_animation_plays_in_a_browser(tmp_path, browser):
    """The render's mp4 (H.264, index first) is the page's video: Chromium loads it whole, knows its
    duration, and decodes its frames when it plays."""
    from fishflow.io.video import VideoWriter

    store = Store(tmp_path / "store")
    clip = tmp_path / "a.mp4"
    with VideoWriter(clip, 25.0, (64, 48)) as w:
        for t in range(20):
            f = np.full((48, 64, 3), 200, np.uint8)
            f[20:28, 2 + 3 * t:12 + 3 * t] = 40
            w.write(f)
    _commit(store, "render", "d" * 24, lambda s: s.write_bytes("video", clip.read_bytes(), kind="mp4"), {})
    flow = Flow("flows/test.yaml", {"render": FlowTask("render", "render", {}, (), ("video",))})
    record = {"run": RUN, "command": "run", "status": "ok", "started": 1767225600.0, "seconds": 1.0,
              "tasks": [{"id": "render", "key": "d" * 24, "status": "ran", "seconds": 1.0}]}
    path = build_report(store, record, flow)
    page = _parse(path)
    assert page.videos == ["render_video.mp4"] and "render_video.mp4" in page.links
    browser.get(path.as_uri())
    state = browser.execute_async_script("""const done = arguments[arguments.length - 1];
        const v = document.querySelector('video');
        v.preload = 'auto';
        const report = () => done([v.readyState, v.error ? v.error.code : null, v.videoWidth, v.duration,
                                   v.getVideoPlaybackQuality().totalVideoFrames]);
        v.onerror = report;
        v.onended = report;
        v.oncanplaythrough = () => { v.loop = false; v.play(); };
        v.load();""")
    assert state[1] is None and state[0] == 4 and state[2] == 64, state
    assert abs(state[3] - 0.8) < 0.05 and state[4] >= 15, state


def _plays(browser, page):
    """Open ``page`` and play its first video to the end: (readyState, error code, width, duration, frames
    decoded)."""
    browser.get(page.as_uri())
    return browser.execute_async_script("""const done = arguments[arguments.length - 1];
        const v = document.querySelector('video');
        v.preload = 'auto'; v.muted = true; v.loop = false; v.playbackRate = 4;
        const report = () => done([v.readyState, v.error ? v.error.code : null, v.videoWidth, v.duration,
                                   v.getVideoPlaybackQuality().totalVideoFrames]);
        v.onerror = report;
        v.onended = report;
        v.oncanplaythrough = () => { v.oncanplaythrough = null; v.play(); };
        v.load();""")


@pytest.mark.slow
def test_export_after_a_run_with_values_and_its_videos_play(synthetic_store, browser, tmp_path):
    """The issue's steps: `fishflow run render -S plan.goals=...`, then `fishflow export render.mp4 --out
    x.mp4` without the -S; the mp4 and the report's video play in Chromium (readyState 4, the play's
    duration, frames decoded)."""
    import os

    from conftest import fishflow

    store = tmp_path / "store"  # a copy of hard links: this test's run leaves the shared store's newest run be
    shutil.copytree(synthetic_store, store, copy_function=os.link)
    fishflow("run", "render", "-S", "plan.goals=[[100,80],[500,300],[200,400]]", store=store, check=0)
    fishflow("export", "render.mp4", "--out", str(tmp_path / "x.mp4"), store=store, check=0)
    frames = len(committed_play(store))
    (tmp_path / "x.html").write_text('<!DOCTYPE html><video src="x.mp4"></video>')
    state = _plays(browser, tmp_path / "x.html")
    print(f"\nexported mp4 in Chromium: readyState {state[0]}, {state[2]} px wide, {state[3]:.2f} s, "
          f"{state[4]} frames decoded of {frames}")
    assert state[1] is None and state[0] == 4 and state[2] == 640 and abs(state[3] - frames / 25) < 0.1, state
    assert state[4] >= frames // 2, state  # at 4x speed a browser may drop some; it decoded the clip
    p = fishflow("report", store=store, check=0)
    page = Path(p.stdout.strip().rpartition("report: ")[2])
    state = _plays(browser, page)
    print(f"report's video: readyState {state[0]}, {state[3]:.2f} s, {state[4]} frames decoded")
    assert state[1] is None and state[0] == 4 and abs(state[3] - frames / 25) < 0.1 and state[4] >= frames // 2
    browser.set_window_size(1280, 900)
    height = browser.execute_script("return document.documentElement.scrollHeight")
    browser.set_window_size(1280, min(int(height) + 100, 12000))
    browser.save_screenshot(str(tmp_path / "report_screenshot.png"))
    browser.set_window_size(1280, 900)


def committed_play(store):
    from conftest import run_record

    rec = run_record(store)
    return Store(store).committed("plan", rec["by_id"]["plan"]["key"]).table("play")["frame"]
