"""A later epoch of a simulated site: the same scene on another date, for testing change detection.

:func:`simulate_epoch` reads a survey folder written by :func:`aeromap.simulate.simulate` (its
``truth/survey.json``) and renders the same site again: the same scene seed and layout with a few
changes drawn (buildings added and removed, trees planted and cut, fields ploughed; the parked cars
always move), under another sun, exposure and season tint, flown along the same lines shifted by a
few metres with new jitter and tag noise.

Besides everything a survey writes, ``truth/`` gets ``changes.tif`` (uint8 on the texture grid: 1
where the ground changed versus the epoch named, 0 elsewhere), ``shadow.tif`` and ``epoch.json``
(the layout edits and the light used). The edits in ``epoch.json`` are cumulative from the seed's
layout, so an epoch of an epoch builds on it: its persistent changes (buildings, trees, fields,
where the cars stand) remain, while the new changes and ``changes.tif`` are relative to the epoch
named by ``epoch_of``.

``truth/ortho.tif`` is the ground under the epoch's sun (shadows), ``truth/albedo.tif`` the unshaded
ground; the exposure and the season tint are the photos' (as a camera's white balance would be),
not in either. A folder to re-fly must have been simulated along its spec's lawnmower (not from a
flight plan's stations).

Edits are JSON dicts: ``{"op": "add_building", "building": {…}}``, ``{"op": "remove_building",
"uid": …}``, ``plant_tree`` / ``cut_tree`` (``tree`` / ``uid``), ``park_vehicle`` /
``remove_vehicle`` (``vehicle`` / ``uid``) and ``{"op": "plough", "field": k, "colour": [r, g, b],
"angle": …, "period": …}`` (a field cell turned to bare soil with new furrows).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from aeromap.errors import InputError
from aeromap.geodesy import crs_name
from aeromap.rasters import write_mask
from aeromap.simulate import (
    FLIGHT_START,
    Flight,
    Layout,
    SurveySpec,
    Tree,
    _Box,
    _line_distance,
    box_footprint,
    crown_footprint,
    draw_layout,
    field_labels,
    flight_stations,
    fly,
    place_vehicles,
    road_mask,
)

#: Seed-sequence tags of an epoch's random streams: its changes, its light, its flight.
CHANGES_STREAM, LOOK_STREAM, FLIGHT_STREAM = 17, 18, 19
#: The kinds of change an epoch draws from (uniformly, among those possible).
KINDS = ("add_building", "remove_building", "plant_tree", "cut_tree", "plough")
#: Bare ploughed soil, before a ±10 % variation.
SOIL = (118, 88, 62)


@dataclass(frozen=True)
class Look:
    """An epoch's light: ``sun`` (azimuth from north clockwise, elevation; degrees), a global
    ``exposure`` factor and a ``season`` tint, per-channel gains (R, G, B)."""

    sun: tuple[float, float]
    exposure: float
    tint: tuple[float, float, float]
    season: str

    @property
    def gains(self) -> tuple[float, float, float]:
        """What every photo of the epoch is multiplied by, per channel (R, G, B)."""
        return tuple(self.exposure * t for t in self.tint)


def read_survey(folder: Path) -> tuple[dict, SurveySpec]:
    """A simulated survey's summary (``truth/survey.json``) and its spec; :class:`InputError` naming
    the folder if it has none."""
    path = Path(folder) / "truth" / "survey.json"
    if not path.is_file():
        raise InputError(f"{folder}: no truth/survey.json there, so it is not a simulated survey "
                         "(--epoch-of needs a folder written by aeromap simulate)")
    summary = json.loads(path.read_text())
    known = {f.name for f in fields(SurveySpec)}
    spec = {k: tuple(v) if isinstance(v, list) else v for k, v in summary["spec"].items() if k in known}
    return summary, SurveySpec(**spec)


def read_epoch(folder: Path) -> dict:
    """``truth/epoch.json`` of ``folder`` if it is an epoch, else the base's: no edits, the first date."""
    path = Path(folder) / "truth" / "epoch.json"
    if path.is_file():
        return json.loads(path.read_text())
    return {"edits": [], "date": FLIGHT_START.isoformat()}


# ------------------------------------------------------------------------------------ edits


def _box(d: dict) -> _Box:
    return _Box(**{**d, "roof": tuple(d["roof"])})


def _as_json(obj) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(obj).items()}


def apply_edits(layout: Layout, edits: list[dict]) -> Layout:
    """``layout`` with ``edits`` (see the module's docstring) applied in order."""
    buildings = {b.uid: b for b in layout.buildings}
    trees = {t.uid: t for t in layout.trees}
    vehicles = {v.uid: v for v in layout.vehicles}
    f = layout.fields
    colour, angle, period = f.colour.copy(), f.angle.copy(), f.period.copy()
    for edit in edits:
        op = edit["op"]
        if op == "add_building":
            box = _box(edit["building"])
            buildings[box.uid] = box
        elif op == "remove_building":
            del buildings[edit["uid"]]
        elif op == "plant_tree":
            tree = Tree(**edit["tree"])
            trees[tree.uid] = tree
        elif op == "cut_tree":
            del trees[edit["uid"]]
        elif op == "park_vehicle":
            car = _box(edit["vehicle"])
            vehicles[car.uid] = car
        elif op == "remove_vehicle":
            del vehicles[edit["uid"]]
        elif op == "plough":
            k = edit["field"]
            colour[k], angle[k], period[k] = edit["colour"], edit["angle"], edit["period"]
        else:
            raise InputError(f"layout edit {edit!r}: unknown op {op!r}")
    return replace(layout, buildings=tuple(buildings.values()), trees=tuple(trees.values()),
                   vehicles=tuple(vehicles.values()), fields=replace(f, colour=colour, angle=angle, period=period))


def _clear(layout: Layout, e: float, n: float, radius: float, gap: float) -> bool:
    """Nothing of ``layout`` (road, building, car, tree crown) within ``radius + gap`` of ``(e, n)``,
    and ``(e, n)`` inside its :attr:`~Layout.inner` area."""
    w, s, east, north = layout.inner
    if not (w < e < east and s < n < north):
        return False
    if any(_line_distance(e, n, road) < radius + road[3] / 2 + gap for road in layout.roads):
        return False
    others = [(b.e, b.n, b.radius) for b in (*layout.buildings, *layout.vehicles)]
    others += [(t.e, t.n, t.radius) for t in layout.trees]
    return all(math.hypot(e - oe, n - on) >= radius + r + gap for oe, on, r in others)


def _new_uid(rng: np.random.Generator) -> int:
    return int(rng.integers(1 << 20, 1 << 31))


def _add_building(layout: Layout, spec: SurveySpec, rng: np.random.Generator, touched: set) -> dict | None:
    w, s, e, n = layout.inner
    for _ in range(200):
        box = _Box(float(rng.uniform(w, e)), float(rng.uniform(s, n)), float(rng.uniform(5, 11)),
                   float(rng.uniform(4, 7)), float(rng.uniform(0, np.pi)), float(rng.uniform(*spec.building_height)),
                   tuple(int(c) for c in rng.integers(60, 180, 3)), _new_uid(rng))
        if _clear(layout, box.e, box.n, box.radius, 2.0):
            touched.add(("building", box.uid))
            return {"op": "add_building", "building": _as_json(box)}
    return None


def _remove_building(layout: Layout, spec: SurveySpec, rng: np.random.Generator, touched: set) -> dict | None:
    left = [b for b in layout.buildings if ("building", b.uid) not in touched]
    if not left:
        return None
    box = left[rng.integers(len(left))]
    touched.add(("building", box.uid))
    return {"op": "remove_building", "uid": box.uid}


def _plant_tree(layout: Layout, spec: SurveySpec, rng: np.random.Generator, touched: set) -> dict | None:
    w, s, e, n = layout.inner
    for _ in range(200):
        tree = Tree(float(rng.uniform(w, e)), float(rng.uniform(s, n)), float(rng.uniform(1.0, 2.5)),
                    float(rng.uniform(2, 5)), _new_uid(rng))
        if _clear(layout, tree.e, tree.n, tree.radius, 0.5):
            touched.add(("tree", tree.uid))
            return {"op": "plant_tree", "tree": _as_json(tree)}
    return None


def _cut_tree(layout: Layout, spec: SurveySpec, rng: np.random.Generator, touched: set) -> dict | None:
    w, s, e, n = layout.inner
    left = [t for t in layout.trees if ("tree", t.uid) not in touched and w < t.e < e and s < t.n < n]
    if not left:
        return None
    tree = left[rng.integers(len(left))]
    touched.add(("tree", tree.uid))
    return {"op": "cut_tree", "uid": tree.uid}


def _plough(layout: Layout, spec: SurveySpec, rng: np.random.Generator, touched: set) -> dict | None:
    w, s, e, n = layout.inner
    seeds = layout.fields.seeds
    left = [k for k in range(len(seeds)) if ("field", k) not in touched
            and w < seeds[k, 0] < e and s < seeds[k, 1] < n]
    if not left:
        return None
    k = int(left[rng.integers(len(left))])
    touched.add(("field", k))
    colour = [float(round(c * rng.uniform(0.9, 1.1))) for c in SOIL]
    return {"op": "plough", "field": k, "colour": colour, "angle": float(np.float32(rng.uniform(0, np.pi))),
            "period": float(np.float32(rng.uniform(0.5, 0.9)))}


_DRAW = {"add_building": _add_building, "remove_building": _remove_building, "plant_tree": _plant_tree,
         "cut_tree": _cut_tree, "plough": _plough}


def draw_changes(layout: Layout, count: int, spec: SurveySpec, rng: np.random.Generator) -> list[dict]:
    """``count`` edits of ``layout`` (kinds drawn uniformly from :data:`KINDS`, each object changed at
    most once; one that cannot be done, e.g. a building on a full site, is drawn again), in order."""
    edits: list[dict] = []
    touched: set = set()
    for _ in range(count):
        for _ in range(20):
            edit = _DRAW[KINDS[rng.integers(len(KINDS))]](layout, spec, rng, touched)
            if edit is not None:
                edits.append(edit)
                layout = apply_edits(layout, [edit])
                break
    return edits


def move_vehicles(layout: Layout, rng: np.random.Generator) -> list[dict]:
    """Edits that drive every parked car off: about half re-park elsewhere along the roads (clear
    of every old spot), and one to three new cars arrive."""
    edits = [{"op": "remove_vehicle", "uid": v.uid} for v in layout.vehicles]
    staying = [v for v in layout.vehicles if rng.random() < 0.5]
    arriving = int(rng.integers(1, 4))
    uids = [v.uid for v in staying] + [_new_uid(rng) for _ in range(arriving)]
    colours = [v.roof for v in staying] + [None] * arriving
    cars = place_vehicles(len(uids), replace(layout, vehicles=()), rng, uids=uids, colours=colours,
                          avoid=layout.vehicles)
    return edits + [{"op": "park_vehicle", "vehicle": _as_json(car)} for car in cars]


def change_mask(before: Layout, after: Layout, edits: list[dict]) -> np.ndarray:
    """Where ``edits`` (turning ``before`` into ``after``) change the ground, (rows, cols) bool on
    the texture grid: the footprints of buildings added or removed, of crowns planted or cut, of
    every car that left or arrived, and the ploughed fields where nothing stands on them."""
    grid = before.texture_grid
    mask = np.zeros(grid.shape, bool)
    old = {("b", b.uid): b for b in before.buildings} | {("v", v.uid): v for v in before.vehicles}
    old_trees = {t.uid: t for t in before.trees}
    ploughed = []
    for edit in edits:
        op = edit["op"]
        if op in ("add_building", "park_vehicle"):
            _mark_box(mask, grid, _box(edit.get("building") or edit["vehicle"]))
        elif op in ("remove_building", "remove_vehicle"):
            _mark_box(mask, grid, old[("b" if op == "remove_building" else "v", edit["uid"])])
        elif op in ("plant_tree", "cut_tree"):
            tree = Tree(**edit["tree"]) if op == "plant_tree" else old_trees[edit["uid"]]
            win, _, crown = crown_footprint(grid, tree)
            mask[win] |= crown
        elif op == "plough":
            ploughed.append(edit["field"])
    if ploughed:
        mask |= np.isin(field_labels(after), ploughed) & ~_covered(after)
    return mask


def _mark_box(mask: np.ndarray, grid, box: _Box) -> None:
    win, _, _, inside = box_footprint(grid, box)
    mask[win] |= inside


def _covered(layout: Layout) -> np.ndarray:
    """What stands on the fields (roads, buildings, cars, crowns), (rows, cols) bool on the texture grid."""
    grid = layout.texture_grid
    cover = road_mask(layout)
    for box in (*layout.buildings, *layout.vehicles):
        _mark_box(cover, grid, box)
    for tree in layout.trees:
        win, _, crown = crown_footprint(grid, tree)
        cover[win] |= crown
    return cover


# ------------------------------------------------------------------------------------ light


def draw_look(rng: np.random.Generator, previous: tuple[float, float] | None,
              sun: tuple[float, float] | None = None) -> Look:
    """A new epoch's light: ``sun`` if given, else an azimuth at least 60° from the ``previous``
    one's (any, if None) and an elevation of 30–60°; an exposure of 0.8–1.2; a season tint, more
    yellow or more green by 3–10 %. The draws are the same whether ``sun`` is given or not."""
    turn = rng.uniform(60, 300) if previous is not None else rng.uniform(0, 360)
    drawn = (float(((previous[0] if previous else 0.0) + turn) % 360), float(rng.uniform(30, 60)))
    exposure = float(rng.uniform(0.8, 1.2))
    amount = float(rng.uniform(0.03, 0.10))
    if rng.random() < 0.5:
        season, tint = "yellow", (1 + amount, 1 + amount / 2, 1 - amount)
    else:
        season, tint = "green", (1 - amount / 2, 1 + amount, 1 - amount / 2)
    return Look(tuple(float(v) for v in sun) if sun is not None else drawn, exposure, tint, season)


# ----------------------------------------------------------------------------------- epochs


def simulate_epoch(out, epoch_of, changes: int, seed: int = 0, sun: tuple[float, float] | None = None,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Render the site of the survey in ``epoch_of`` on a later date into ``out``; returns the
    summary (``survey.json``'s) with the epoch's record (``epoch.json``'s) under ``"epoch"``.

    ``changes`` layout edits drawn from ``seed`` (the epoch's own; the scene's seed stays), the
    cars moved, the light (:func:`draw_look`; ``sun`` = (azimuth, elevation) degrees overrides its
    sun), the lawnmower shifted by up to ±0.3 of the line and photo spacings. Writes what
    :func:`aeromap.simulate.fly` writes plus ``truth/changes.tif`` (uint8, texture grid: 1 where
    the ground changed versus ``epoch_of``), ``truth/shadow.tif`` and ``truth/epoch.json``.
    """
    if changes < 0:
        raise InputError(f"changes={changes}: should be at least 0")
    summary, spec = read_survey(epoch_of)
    parent = read_epoch(epoch_of)
    crs, stations = flight_stations(spec)
    if crs_name(crs) != summary["crs"]:
        raise InputError(f"{epoch_of}: its survey was not flown as its spec's lawnmower (CRS {summary['crs']}), "
                         "so no later epoch can re-fly it")
    bounds = tuple(summary["bounds"])
    before = apply_edits(draw_layout(spec, bounds, crs), parent["edits"])
    rng = np.random.default_rng([seed, CHANGES_STREAM])
    edits = draw_changes(before, changes, spec, rng)
    edits += move_vehicles(apply_edits(before, edits), rng)
    after = apply_edits(before, edits)
    look_rng = np.random.default_rng([seed, LOOK_STREAM])
    look = draw_look(look_rng, spec.sun, sun)
    shift = _shift(spec, look_rng)
    date = datetime.fromisoformat(parent["date"]) + timedelta(days=int(look_rng.integers(20, 400)),
                                                               hours=float(look_rng.uniform(-2, 4)))
    flight = Flight(stations + [shift[0], shift[1], 0.0], np.random.default_rng([seed, FLIGHT_STREAM]), date,
                    look.gains, targets_over=stations)
    result = fly(out, replace(spec, sun=look.sun), after, bounds, flight, progress)
    write_mask(Path(out) / "truth" / "changes.tif", change_mask(before, after, edits), after.texture_grid)
    record = {"epoch_of": str(Path(epoch_of).resolve()), "seed": seed, "date": date.isoformat(),
              "sun": list(look.sun), "exposure": look.exposure, "tint": list(look.tint), "season": look.season,
              "shift_m": list(shift), "counts": dict(Counter(e["op"] for e in edits)), "changes": edits,
              "edits": parent["edits"] + edits}
    (Path(out) / "truth" / "epoch.json").write_text(json.dumps(record, indent=1))
    return {**result, "epoch": record}


def _shift(spec: SurveySpec, rng: np.random.Generator) -> tuple[float, float]:
    """The flight lines' offset (E, N) in metres: up to ±0.3 of the line and the photo spacings."""
    across, along = spec.footprint
    spacing = np.array([across * (1 - spec.side_overlap), along * (1 - spec.front_overlap)])
    return tuple(float(v) for v in rng.uniform(-0.3, 0.3, 2) * spacing)
