"""The options a task takes: NodeODM's names where aeromap means the same thing, plus
``true-ortho``; their listing for ``GET /options`` and their mapping onto :class:`MapConfig`."""

from __future__ import annotations

import os
from dataclasses import dataclass

from aeromap.pipeline import MapConfig, Mode

#: aeromap map's stages, in order (the domain of ``rerun-from``).
STAGES = ("photos", "poses", "sfm", "terrain", "dsm", "ortho")


class OptionError(ValueError):
    """A task option whose value is not of its type or domain; the message names it."""

    def __init__(self, message: str, option: str = "options"):
        super().__init__(message)
        self.option = option


@dataclass(frozen=True)
class Option:
    """One entry of ``GET /options``: NodeODM's fields, the value always a string."""

    name: str
    type: str                     # "bool", "int", "float" or "enum"
    value: str                    # the default
    domain: str | list[str]
    help: str

    def parse(self, raw: object) -> bool | int | float | str:
        """``raw`` (a JSON value or its string) as this option's type; :class:`OptionError` if not."""
        text = str(raw).strip()
        try:
            if self.type == "bool":
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                return text.lower() in ("true", "1")
            if self.type == "int":
                number = float(text)
                if not number.is_integer() or number < 1:
                    raise ValueError
                return int(number)
            if self.type == "float":
                value = float(text)
                if not 0 <= value < float("inf"):
                    raise ValueError
                return value
            if text not in self.domain:
                raise ValueError
            return text
        except ValueError:
            raise OptionError(f"{self.name}: {raw!r} is not {_expected(self)}", self.name) from None


def _expected(option: Option) -> str:
    if option.type == "enum":
        return "one of " + ", ".join(repr(d) for d in option.domain)
    return {"bool": "true or false", "int": "a positive integer", "float": "a non-negative number"}[option.type]


OPTIONS = (
    Option("fast-orthophoto", "bool", "false", "bool",
           "Skip the reconstruction: poses from the photos' GPS/IMU tags over a level plane at the take-off "
           "height (aeromap's quick mode). Fastest; seams show where relief is strong."),
    Option("true-ortho", "bool", "false", "bool",
           "A true orthophoto: a DSM matched from the photos, every photo used only where it sees the "
           "surface (buildings stand upright, no leaning walls). Also writes the DSM."),
    Option("orthophoto-resolution", "float", "0", "non-negative float",
           "Orthophoto resolution in cm / pixel; 0 = the photos' ground sample distance."),
    Option("dsm", "bool", "false", "bool", "Write a digital surface model, matched from the photos (odm_dem/dsm.tif)."),
    Option("dtm", "bool", "false", "bool", "Write the digital terrain model (odm_dem/dtm.tif)."),
    Option("tiles", "bool", "false", "bool",
           "Also write XYZ tiles of the orthophoto (orthophoto_tiles/ in all.zip). The node's own viewer "
           "does not need them: it renders the tiles it shows when they are asked for."),
    Option("max-concurrency", "int", str(os.cpu_count() or 1), "positive integer",
           "The most processes a task uses for its per-photo work."),
    Option("rerun-from", "enum", "", ["", *STAGES],
           "On restart, run again from this stage on (empty: from the first stage whose inputs changed)."),
)
BY_NAME = {o.name: o for o in OPTIONS}


def check_options(raw: object) -> list[dict]:
    """``raw`` (a list of ``{"name", "value"}``, as clients send) checked: unknown names dropped,
    as NodeODM does; a bad value raises :class:`OptionError` naming the option."""
    if not isinstance(raw, list) or not all(isinstance(o, dict) and "name" in o for o in raw):
        raise OptionError('options must be a JSON list of {"name": ..., "value": ...}')
    checked = {}
    for item in raw:
        option = BY_NAME.get(str(item["name"]))
        if option is not None:
            checked[option.name] = option.parse(item.get("value", ""))
    return [{"name": name, "value": value} for name, value in checked.items()]


def option_values(options: list[dict]) -> dict[str, object]:
    """``{name: value}`` of a task's options (the ``[{"name", "value"}]`` list clients send)."""
    return {o["name"]: o["value"] for o in options}


def map_config(options: list[dict], scheduler: str | None = None, resume: bool = False) -> MapConfig:
    """The :class:`MapConfig` of a task's checked ``options``."""
    values = option_values(options)
    mode = Mode.QUICK if values.get("fast-orthophoto") else Mode.TRUE if values.get("true-ortho") else Mode.FULL
    resolution = values.get("orthophoto-resolution") or None
    address = scheduler is not None and "://" in scheduler       # a cluster's workers are its own
    return MapConfig(mode=mode, resolution=resolution / 100 if resolution else None,
                     write_dsm=bool(values.get("dsm")) and mode is Mode.FULL,
                     workers=None if address else values.get("max-concurrency"), scheduler=scheduler, resume=resume)
