"""Parameters: one frozen dataclass per ``params.yaml`` section, built and validated in one place.

``params.yaml`` holds every value with its meaning and unit; a test keeps it and these dataclasses in
sync. Values given on the command line (``-S section.key=value``) are read as YAML.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

from ..errors import FishflowError, ProblemList, did_you_mean, short, yaml_problem

__all__ = ["SECTIONS", "Params", "load_params", "overlay", "parse_override", "split_sweep_values", "section", "frame_fields",
           "frame_problems", "read_yaml_text", "LARGEST"]

SECTIONS: dict[str, type] = {}


def section(name: str):
    """Register a frozen dataclass as the schema of ``params.yaml`` section ``name``."""

    def deco(cls):
        cls = dataclass(frozen=True)(cls)
        SECTIONS[name] = cls
        cls.section_name = name
        return cls

    return deco


def _p(default, lo=None, hi=None, help="", check=None, frame=None):
    """A parameter: default, allowed range, meaning; ``check(value)`` returns what is wrong or None.
    ``frame``: ``"box"`` ([x0, y0, x1, y1]) or ``"points"`` ([[x, y], ...]), px, which must lie in the
    frame (checked once its size is known: :func:`frame_problems`)."""
    return field(default=default, metadata={"min": lo, "max": hi, "help": help, "check": check, "frame": frame})


# Every number must be finite, and where no range bounds it, within +-2**53: float64 holds every integer
# only up to there, and nothing the parameters measure (pixels, frames, seeds, costs) comes near it.
LARGEST = 2 ** 53

# What YAML may stand for. An alias repeats what its anchor names without copying it, so a few hundred
# bytes can stand for billions of values (10 levels of 9 aliases: 9**10), which formatting a message or
# a cache key would expand. The largest real value, a list of goals, is some thousands.
MAX_VALUES = 100_000
MAX_CHARS = 1_000_000  # of all strings, as expanded
MAX_DEPTH = 20  # lists and mappings inside one another
MAX_FILE_BYTES = 4 << 20


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bad_number(value, lo=None, hi=None):
    """``(number, what is wrong)`` for the first number in ``value`` (a number, or lists and mappings of
    them) that is NaN, infinite or beyond ``LARGEST`` in a direction ``lo``/``hi`` leave open; or None."""
    todo = [value]
    while todo:
        v = todo.pop()
        if isinstance(v, dict):
            todo.extend(v.values())
        elif isinstance(v, (list, tuple, set, frozenset)):
            todo.extend(v)
        elif _number(v):
            if isinstance(v, float) and not math.isfinite(v):
                return v, "is not a finite number"
            if (hi is None and v > LARGEST) or (lo is None and v < -LARGEST):
                return v, "is beyond +-2**53, larger than any value a parameter takes"
    return None


def _container(v) -> bool:
    return isinstance(v, (list, tuple, dict, set, frozenset))


def _children(v):
    if isinstance(v, dict):
        return [x for kv in v.items() for x in kv]
    return list(v)


def expansion_problem(data):
    """What is wrong with the size of ``data`` (as ``yaml.safe_load`` built it), or None: its values
    and characters counted as if every alias were written out, without expanding any (each list or
    mapping is counted once, then reused); an alias inside what it names (a recursive value) and
    lists nested deeper than ``MAX_DEPTH`` are refused too."""
    if not _container(data):
        return f"a string of {len(data)} characters is over {MAX_CHARS}" if isinstance(data, str) and \
            len(data) > MAX_CHARS else None
    sizes: dict[int, tuple[int, int]] = {}  # id -> (values, characters) as expanded
    on_path: set[int] = set()
    stack = [(data, False, 1)]
    while stack:
        obj, finished, depth = stack.pop()
        k = id(obj)
        if finished:
            on_path.discard(k)
            n, c = 1, 0
            for x in _children(obj):
                xn, xc = sizes[id(x)] if _container(x) else (1, len(x) if isinstance(x, (str, bytes)) else 0)
                n, c = n + xn, c + xc
            sizes[k] = (n, c)
            if n > MAX_VALUES or c > MAX_CHARS:  # totals only grow from here on
                break
            continue
        if k in sizes:
            continue
        if k in on_path:
            return "an alias refers to a value that holds it (a recursive value)"
        if depth > MAX_DEPTH:
            return f"lists and mappings are nested more than {MAX_DEPTH} deep"
        on_path.add(k)
        stack.append((obj, True, depth))
        stack.extend((x, False, depth + 1) for x in _children(obj) if _container(x) and id(x) not in sizes)
    n, c = sizes.get(id(obj), (0, 0))
    if n > MAX_VALUES:
        return f"it stands for more than {MAX_VALUES} values once its aliases (*name) are expanded"
    if c > MAX_CHARS:
        return f"it stands for more than {MAX_CHARS} characters once its aliases (*name) are expanded"
    return None


def read_yaml_text(text: str, what: str):
    """``text`` read with ``yaml.safe_load``, refused (FishflowError naming ``what``) unless valid YAML
    of a size :func:`expansion_problem` allows: checked before anything formats or copies it."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise FishflowError(f"{what} is not valid YAML: {yaml_problem(e)}") from None
    except RecursionError:
        raise FishflowError(f"{what} is not valid YAML: lists and mappings are nested too deep") from None
    except ValueError as e:  # what a constructor refuses: an integer of more than 4300 digits
        raise FishflowError(f"{what} is not valid YAML: {str(e)[:120]}") from None
    wrong = expansion_problem(data)
    if wrong:
        raise FishflowError(f"{what}: {wrong}; no parameter needs that many: write the values out") from None
    return data


def _box(value):
    """None, or [x0, y0, x1, y1] in px with x0 < x1 and y0 < y1."""
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 4 or not all(_number(v) for v in value):
        return "expected [x0, y0, x1, y1] (4 numbers, px) or null"
    if not (value[0] < value[2] and value[1] < value[3]):
        return "expected x0 < x1 and y0 < y1"
    return None


def _points(value):
    """None, or a non-empty list of [x, y] positions in px."""
    if value is None:
        return None
    if not isinstance(value, (list, tuple)):
        return "expected a list of goals [[x, y], ...] (px) or null"
    if not len(value):
        return "give at least one goal, e.g. [[100, 80]], or null for the A-B-C scenario"
    for g in value:
        if not isinstance(g, (list, tuple)) or len(g) != 2 or not all(_number(v) for v in g):
            return f"each goal is [x, y] in px, e.g. [[100, 80], [500, 300]]; {short(g)} is not"
    return None


def _which_fish(value):
    if isinstance(value, str) and value not in ("all", "largest", "longest"):
        return "use 'all', 'largest', 'longest' or a track id (an integer >= 0)"
    if isinstance(value, int) and value < 0:
        return "a track id is an integer >= 0"
    return None


# ---------------------------------------------------------------- ingest
@section("source")
class SourceParams:
    path: Optional[str] = field(default=None, metadata={
        "help": "video file or folder of numbered images; null = synthetic clip (relative: to the params "
                "file that names it, or on the command line to the current directory)", "path": True})
    chunk: int = _p(32, 1, 4096, "frames per zarr chunk and per dask task")
    compress: bool = _p(False, help="compress the stored frames (smaller store, about 2x slower ingest)")
    start: int = _p(0, 0, None, "first frame to read")
    stop: Optional[int] = _p(None, 0, None, "frame after the last one to read; null = to the end")


@section("synthetic")
class SyntheticParams:
    frames: int = _p(1200, 1, 1_000_000, "clip length in frames")
    width: int = _p(640, 64, 8192, "frame width, px")
    height: int = _p(480, 64, 8192, "frame height, px")
    seed: int = _p(0, 0, None, "random seed of the fish's path and the noise")
    color: Literal["dark", "koi"] = _p("dark", help="fish colour scheme: dark (a dark carp) or koi (a pale koi)")
    fish_length: Optional[float] = _p(None, 8, None, "body length, px; null = 0.18 x min(width, height)")
    fps: float = _p(25.0, 1, 1000, "frames per second")
    rest_fraction: float = _p(0.0, 0.0, 0.95, "share of the time the fish rests (stops, keeps its heading), in "
                              "bouts of 2-5 s; 0 = it never rests")


@section("background")
class BackgroundParams:
    samples: int = _p(50, 3, 10_000, "evenly spaced frames whose median is the clean tank plate")


@section("segment")
class SegmentParams:
    polarity: Literal["auto", "dark", "light"] = _p(
        "auto", help="auto: decided from the frames sampled for the plate (logged); dark: fish darker than "
                     "the tank; light: fish lighter than the tank")
    threshold: int = _p(25, 1, 255, "grey-level difference from the plate that marks a fish pixel")
    edge_fraction: float = _p(0.5, 0.0, 1.0, "outline refinement: keep pixels above this fraction of the "
                              "blob's own contrast (0 = off)")
    open_radius: int = _p(1, 0, 20, "morphological opening radius, px (removes noise specks)")
    close_radius: int = _p(1, 0, 20, "morphological closing radius, px (fills small holes)")
    min_area: int = _p(60, 1, None, "smallest blob kept, px")
    roi: Optional[list] = _p(None, help="region of interest [x0, y0, x1, y1] in px; null = whole frame",
                             check=_box, frame="box")
    wall_margin: int = _p(2, 0, None, "a blob within this many px of the ROI/frame border touches the wall")


@section("track")
class TrackParams:
    fish: Union[str, int] = _p("all", help="which fish are source material: 'all' (every track), 'largest' "
                               "(per frame), 'longest' track (the paper's one fish), or a track id",
                               check=_which_fish)
    min_frames: int = _p(10, 1, None, "with fish 'all': tracks of fewer frames are left out (fragments)")
    gate_px: float = _p(30.0, 1, None, "largest centroid jump between frames for one track, px")
    max_gap: int = _p(2, 0, 100, "frames a track may go unseen and still continue")
    merge_area_factor: float = _p(1.6, 1.0, None, "a blob this many times the typical area is merged fish")


@section("sprites")
class SpriteParams:
    size: int = _p(0, 0, 1024, "sprite side, px; 0 = 1.3 x the median blob extent, rounded up to 8")
    feather: float = _p(1.0, 0, 20, "alpha feather (Gaussian sigma), px")


# ---------------------------------------------------------------- motion parameters
@section("posture")
class PostureParams:
    method: Literal["skimage", "opencv"] = _p("skimage", help="thinning: scikit-image skeletonize or OpenCV")
    delta: int = _p(5, 1, 100, "window of the swimming mode and the controls (Eq. 3), frames")
    threshold_deg: float = _p(10.0, 0, 180, "heading change over delta that counts as turning, deg")
    centred: bool = _p(True, help="swimming mode from a window centred on the frame (else forward)")
    fps_motion_px: float = _p(1.5, 0, None, "speed above which the head must point along the motion, px/frame")
    max_jump_deg: float = _p(90.0, 1, 180, "a frame whose heading turned more than this since the previous "
                             "frame is not used, deg")
    contact_frames: int = _p(12, 1, 100, "frames drawn on the contact sheet")


# ---------------------------------------------------------------- video loops
@section("features")
class FeatureParams:
    size: int = _p(48, 8, 256, "side of the downsampled, alpha-masked sprite, px")
    channels: Literal["grey", "grey_alpha"] = _p("grey", help="grey shading, or shading plus silhouette")


@section("distance")
class DistanceParams:
    tile: int = _p(0, 0, 8192, "tile side of the parallel full distance map, rows; 0 = auto (tileplan.auto_tile)")
    gated_tile: int = _p(64, 8, 8192, "tile side of the gated map (smaller tiles skip more failing pairs)")
    area_threshold: float = _p(0.02, 0, None, "Eq. 6-c: largest motion-area difference of a compared pair "
                                              "(area / length^2)")
    filter_m: int = _p(2, 0, 8, "dynamics filter half-window m (binomial weights over 2m frames)")
    method: Literal["auto", "dense", "knn"] = _p("auto", help="transitions from the dense map (the paper's "
                                                 "figures) or a k-nearest-neighbour table (memory O(n k)); "
                                                 "auto = dense up to dense_max_rows rows")
    dense_max_rows: int = _p(5000, 2, None, "method auto: the most rows of a dense map")
    knn_k: int = _p(32, 1, 1024, "method knn: candidates kept per row (the cheapest cells of its filtered map row)")


@section("loops")
class LoopParams:
    min_length: int = _p(10, 2, None, "shortest loop, frames")
    threshold_factor: float = _p(1.5, 0, None, "jump cost threshold, in typical consecutive-frame distances")
    neighbourhood: int = _p(5, 1, 51, "a kept jump is the cost minimum in this square window")
    knn_k_max: int = _p(256, 0, 8192, "kNN rows with all distance.knn_k under the threshold: up to this many; 0 off")
    alpha: float = _p(0.99, 0, 1, "future-cost discount")
    p: float = _p(2.0, 0.5, 4, "future-cost exponent")
    use_gate: bool = _p(True, help="find loops on the Eq. 6 gated map (else on the full map)")
    table_max_frames: Optional[int] = _p(None, 1, None, "position table: every pair of endpoints at most this "
                                         "many frames apart; null = each endpoint and the next one of its run")
    max_rotation_deg: float = _p(180.0, 0, 180, "rotation-invariant transitions: features of each sprite turned "
                                 "to a canonical heading, and a transition may turn what follows by up to this "
                                 "much, deg; 0 = the paper's (no rotation, Eq. 6's orientation condition)")


# ---------------------------------------------------------------- motion model and NN play
@section("model")
class ModelParams:
    hidden: int = _p(20, 1, 1000, "hidden units of the 3-layer back-propagation network")
    epochs: int = _p(200, 1, 100_000, "training epochs")
    lr: float = _p(0.5, 0, 10, "SGD learning rate")
    momentum: float = _p(0.5, 0, 1, "SGD momentum")
    batch_size: int = _p(32, 1, 100_000, "samples per SGD step")
    val_fraction: float = _p(0.2, 0.01, 0.9, "share of samples held out for validation")
    n_blocks: int = _p(5, 1, 1000, "contiguous blocks of time that make up the validation share")
    seed: int = _p(0, 0, None, "seed of the weights, the batches and the split")
    anneal: bool = _p(True, help="learning rate falls linearly from lr to lr/epochs over training")


@section("synth_db")
class SynthDbParams:
    per_cell: int = _p(4, 1, 100, "source images per swimming mode, spread over the motion areas seen")
    min_per_cell: int = _p(2, 1, 100, "fewest images in every (orientation, mode) cell of a mode seen")


@section("nn_play")
class NNPlayParams:
    budget_factor: float = _p(3.0, 1, 100, "frames allowed per goal, in multiples of distance / speed")


@section("gateways")
class GatewayParams:
    threshold_factor: float = _p(3.0, 0, None, "gateway distance limit, in typical consecutive-frame distances")
    max_per_image: int = _p(8, 0, None, "closest source frames kept per database image (0 = all within the limit)")


@section("graph")
class GraphParams:
    play_cost: float = _p(0.01, 0, None, "cost of playing on one frame")
    jump_cost: Literal["cost", "future_cost"] = _p("cost", help="loop jump edge cost: jump cost or future cost")


@section("plan")
class PlanParams:
    goals: Optional[list] = _p(None, help="goal positions [[x, y], ...], px; null = scenario A-B-C",
                               check=_points, frame="points")
    random_goals: int = _p(0, 0, 10_000, "instead of goals: this many random goals in the legal area")
    seed: int = _p(0, 0, None, "seed of random goals and of the NN mode's speed draws")
    legal: Optional[list] = _p(None, help="legal area [x0, y0, x1, y1], px; null = frame (or ROI) minus margin",
                               check=_box, frame="box")
    legal_margin: float = _p(0.6, 0, 10, "margin of the default legal area, in body lengths")
    cost_bound: float = _p(2.0, 0, None, "largest graph cost of the way to a loop or gateway")
    horizon: int = _p(150, 1, 100_000, "most frames of one committed plan")
    max_turn_deg: float = _p(135.0, 0, 180, "a jump or segment turning the fish more than this is refused")
    min_nn_frames: int = _p(8, 0, 10_000, "frames in NN mode before switching back is considered")
    max_frames: int = _p(20000, 1, None, "most output frames")


def _fish_counts(value):
    counts = [value] if isinstance(value, int) else value
    if not counts or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in counts):
        return "must be a number of fish >= 1, or a list of them (one per source)"
    return f"{sum(counts)} fish: at most 64 in one tank" if sum(counts) > 64 else None


def _timed_points(width):  # [[frame, x, y], ...] (width 3) or [[frame, x, y, k], ...] (width 4)
    def check(value):
        if value is not None and not (isinstance(value, list) and all(
                isinstance(v, list) and len(v) == width and all(_number(c) for c in v) and v[0] >= 0
                and (width == 3 or v[3] >= 1) for v in value)):
            return f"must be a list of {'[frame, x, y]' if width == 3 else '[frame, x, y, k]'} entries, frames >= 0"
    return check


@section("aquarium")
class AquariumParams:
    fish: Union[int, list] = _p(16, help="fish in the tank: a number (dealt to the sources in turn) or one "
                                         "number per source", check=_fish_counts)
    frames: int = _p(3000, 1, 1_000_000, "frames to play")
    seed: int = _p(0, 0, None, "seed of the starts, the wander targets, random goals and each fish's draws")
    goals: Optional[list] = _p(None, help="goals handed to the nearest fish: [[frame, x, y], ...], px",
                               check=_timed_points(3))
    random_goals: int = _p(0, 0, 10_000, "instead of goals: this many random goals in the tank, handed to the "
                                         "nearest fish at evenly spaced frames")
    feeds: Optional[list] = _p(None, help="feeds: [[frame, x, y, k], ...]: the k fish nearest to (x, y) swim "
                                          "to it", check=_timed_points(4))
    lookahead: int = _p(25, 1, 1000, "frames of every fish's plan checked for collisions each frame")
    margin: float = _p(20.0, 0, 1000, "room (px) plans keep between two fish beyond touching (bodies, and "
                                      "centroids half a body apart)")
    legal_margin: float = _p(0.3, 0, 10, "margin of the tank's legal area, in body lengths of the largest fish")


@section("render")
class RenderParams:
    crossfade: int = _p(3, 0, 100, "frames of crossfade at jumps and mode switches")
    gif_stride: int = _p(2, 1, 100, "GIF preview: every n-th frame")
    gif_scale: float = _p(0.5, 0.05, 1, "GIF preview: scale")
    gif_max_frames: int = _p(300, 1, 100_000, "GIF preview: most frames")


@dataclass(frozen=True)
class Params:
    """All sections, validated. ``values`` is the plain nested dict (for records and cache keys)."""

    sections: dict

    def __getitem__(self, name):
        return self.sections[name]

    def as_dict(self) -> dict:
        return {k: dataclasses.asdict(v) for k, v in self.sections.items()}


def _type_ok(value, tp) -> tuple[bool, str]:
    origin = typing.get_origin(tp)
    if tp is Any:
        return True, "any"
    if origin is Literal:
        allowed = typing.get_args(tp)
        return value in allowed, "one of " + ", ".join(repr(a) for a in allowed)
    if origin is Union:
        results = [_type_ok(value, a) for a in typing.get_args(tp)]
        return any(r[0] for r in results), " or ".join(r[1] for r in results)
    if tp is type(None):
        return value is None, "null"
    if tp is bool:
        return isinstance(value, bool), "true/false"
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool), "an integer"
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    if tp is str:
        return isinstance(value, str), "a string"
    if tp in (list, tuple) or origin in (list, tuple):
        return isinstance(value, (list, tuple)), "a list"
    if tp is dict or origin is dict:
        return isinstance(value, dict), "a mapping"
    return True, str(tp)


def _check_value(sec: str, f: dataclasses.Field, value, hints, problems: list[str], where: str):
    ok, allowed = _type_ok(value, hints[f.name])
    if not ok:
        hint = did_you_mean(value, typing.get_args(hints[f.name]), list_allowed=False) if (
            typing.get_origin(hints[f.name]) is Literal and isinstance(value, str)) else ""
        problems.append(f"{where}: '{sec}.{f.name}' = {short(value)} is not {allowed}{hint}")
        return value
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    bad = _bad_number(value, lo, hi)  # before the range: every comparison with NaN is false
    if bad:
        number, wrong = bad
        inside = "" if number is value else f": {short(number)}"
        problems.append(f"{where}: '{sec}.{f.name}' = {short(value)}{inside} {wrong}")
        return value
    if isinstance(value, int) and not isinstance(value, bool) and hints[f.name] in (float, Optional[float]):
        value = float(value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if lo is not None and value < lo or hi is not None and value > hi:
            rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
            problems.append(f"{where}: '{sec}.{f.name}' = {short(value)} is out of range {rng}")
    check = f.metadata.get("check")
    wrong = check(value) if check is not None else None
    if wrong:
        problems.append(f"{where}: '{sec}.{f.name}' = {short(value)}: {wrong}")
    return value


def frame_fields() -> dict[str, str]:
    """``{"section.key": "box" | "points"}``: the parameters that are regions or points of the frame."""
    return {f"{sec}.{f.name}": f.metadata["frame"] for sec, cls in SECTIONS.items()
            for f in dataclasses.fields(cls) if f.metadata.get("frame")}


def frame_problems(values: dict, width: int, height: int, frame: str = "frame") -> list[str]:
    """What lies outside the ``width`` x ``height`` frame (px, x right, y down; ``frame`` names it in the
    messages) among ``values`` (``{"section.key": value}``, already validated), for the parameters
    :func:`frame_fields` names; values of other parameters and None are passed over."""
    kinds, problems = frame_fields(), []
    inside = f"inside the {width}x{height} {frame} (x from 0 to {width}, y from 0 to {height})"
    for name, value in values.items():
        kind = kinds.get(name)
        if value is None or kind is None:
            continue
        if kind == "box":
            x0, y0, x1, y1 = value
            if min(x0, y0) < 0 or x1 > width or y1 > height:
                problems.append(f"'{name}' = {short(value)} is not {inside}")
        else:
            out = next((g for g in value if not (0 <= g[0] <= width and 0 <= g[1] <= height)), None)
            if out is not None:
                problems.append(f"'{name}': the goal {short(out)} is not {inside}")
    return problems


def parse_override(text: str) -> tuple[str, Any]:
    """``"segment.threshold=30"`` -> ``("segment.threshold", 30)``; the value is read as YAML."""
    key, eq, raw = text.partition("=")
    if not eq or "." not in key:
        raise FishflowError(f"-S {short(text)}: expected section.key=value, e.g. -S segment.threshold=30")
    return key.strip(), read_yaml_text(raw, f"-S {short(text)}: the value")


def split_sweep_values(raw: str) -> list[str]:
    """Split ``"1,2,[3,4]"`` on top-level commas only: ``['1', '2', '[3,4]']``."""
    out, depth, cur = [], 0, ""
    for ch in raw:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [v.strip() for v in out]


def read_text_bounded(path, what: str, most: int = MAX_FILE_BYTES) -> str:
    """The text of the file ``path``, refused (FishflowError naming ``what``) if it cannot be read, is
    not UTF-8, or holds more than ``most`` bytes (a device or a log named by mistake)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(most + 1)
    except OSError as e:
        raise FishflowError(f"cannot read {what} {path}: {e.strerror}") from None
    if len(raw) > most:
        raise FishflowError(f"{what} {path} holds more than {most >> 20} MiB: is it the right file?")
    try:
        return raw.decode()
    except UnicodeDecodeError as e:
        raise FishflowError(f"{what} {path} is not UTF-8 text (byte {e.start})") from None


def _read_yaml(path: Path) -> dict:
    text = read_text_bounded(path, "parameters file")
    data = read_yaml_text(text, str(path)) or {}
    if not isinstance(data, dict):
        raise FishflowError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    return data


def load_params(files, overrides=()) -> Params:
    """Read parameter files (later ones override earlier ones) and ``-S`` overrides; validate all.

    Every problem (unknown section or key, with a close match; wrong type; out of range) is collected and
    raised once as a :class:`ProblemList`.
    """
    problems: list[str] = []
    merged: dict[str, dict] = {name: {} for name in SECTIONS}
    origin: dict[str, str] = {}
    for path in files:
        data = _read_yaml(Path(path))
        for sec, body in data.items():
            if sec not in SECTIONS:
                problems.append(f"{path}: unknown section '{sec}'{did_you_mean(sec, SECTIONS)}")
                continue
            if body is None:
                continue
            if not isinstance(body, dict):
                problems.append(f"{path}: section '{sec}' must be a mapping")
                continue
            paths = {f.name for f in dataclasses.fields(SECTIONS[sec]) if f.metadata.get("path")}
            for k, v in body.items():
                if k in paths and isinstance(v, str) and v and not Path(v).is_absolute() and "://" not in v:
                    v = str(Path(path).resolve().parent / v)  # a file's relative path: relative to that file
                merged[sec][k] = v
                origin[f"{sec}.{k}"] = str(path)
    for key, v in overrides:
        wrong = expansion_problem(v)  # values given here, not read by parse_override, are held to it too
        if wrong:
            raise FishflowError(f"-S {short(key)}: {wrong}")
        sec, _, k = key.partition(".")
        merged.setdefault(sec, {})[k] = v
        origin[key] = "-S"
    sections = {}
    for sec, body in merged.items():
        if sec not in SECTIONS:
            problems.append(f"-S: unknown section '{sec}'{did_you_mean(sec, SECTIONS)}")
            continue
        cls = SECTIONS[sec]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for k, v in body.items():
            where = origin.get(f"{sec}.{k}", "params")
            if k not in fields:
                problems.append(f"{where}: unknown parameter '{sec}.{k}'"
                                f"{did_you_mean(k, fields, prefix=sec + '.')}")
                continue
            kwargs[k] = _check_value(sec, fields[k], v, hints, problems, where)
        if not problems:
            sections[sec] = cls(**kwargs)
    if problems:
        raise ProblemList("the parameters", problems)
    return Params(sections)


def overlay(params: Params, values: dict, where: str) -> Params:
    """``params`` with ``values`` (``{"section.key": value}``, a flow task's ``with``; names already checked)
    put over them, each checked as a parameter file's value is; all problems raised at once."""
    problems: list[str] = []
    changed: dict[str, dict] = {}
    for key, v in values.items():
        sec, _, k = key.partition(".")
        field_ = next(f for f in dataclasses.fields(SECTIONS[sec]) if f.name == k)
        changed.setdefault(sec, {})[k] = _check_value(sec, field_, v, typing.get_type_hints(SECTIONS[sec]), problems, where)
    if problems:
        raise ProblemList("the parameters", problems)
    return Params({sec: dataclasses.replace(obj, **changed.get(sec, {})) for sec, obj in params.sections.items()})
