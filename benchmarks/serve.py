"""The same photos through ``aeromap map`` and through PyODM → ``aeromap serve``, in one run.

The server's task does what the command does and then tiles the orthophoto (orthophoto_tiles/)
and packs all.zip, so the command is timed both alone and followed by ``aeromap tiles``; the
server is timed from PyODM's ``create_task`` (the upload) to the end of ``download_zip``. Rounds
alternate which of the two goes first. The server is started once, before the rounds (as a node
is), on a free loopback port.

    python benchmarks/serve.py                      # brighton_beach_dji (18 photos), full mode, 2 rounds
    python benchmarks/serve.py --images DIR --mode quick --rounds 3

Target (issue 15): the server's overhead ≤ 5 % of the wall time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rasterio

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.nodes import ServerProcess  # noqa: E402

CLI = [sys.executable, "-m", "aeromap.cli"]
DEFAULT_IMAGES = Path(__file__).resolve().parents[2] / "shared" / "data" / "brighton_beach_dji" / "images"


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    return time.perf_counter() - start


def by_command(images: Path, out: Path, mode: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    mapped = timed([*CLI, "map", str(images), "-o", str(out / "map"), "--mode", mode, "--quiet"])
    tiled = timed([*CLI, "tiles", str(out / "map" / "orthophoto.tif"), "-o", str(out / "web"), "--quiet"])
    return {"map_s": mapped, "map_tiles_s": mapped + tiled, "ortho": out / "map" / "orthophoto.tif"}


def by_server(node, images: Path, out: Path, mode: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    photos = sorted(str(p) for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff"))
    options = {"fast-orthophoto": mode == "quick", "true-ortho": mode == "true"}
    start = time.perf_counter()
    task = node.create_task(photos, options)
    uploaded = time.perf_counter()
    task.wait_for_completion(interval=0.25)
    done = time.perf_counter()
    task.download_assets(str(out))
    end = time.perf_counter()
    info = task.info()
    return {"wall_s": end - start, "upload_s": uploaded - start, "processing_s": info.processing_time / 1000,
            "download_s": end - done, "ortho": out / "odm_orthophoto" / "odm_orthophoto.tif"}


def same_pixels(a: Path, b: Path) -> bool:
    with rasterio.open(a) as ra, rasterio.open(b) as rb:
        return ra.shape == rb.shape and ra.transform == rb.transform and np.array_equal(ra.read(), rb.read())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES)
    parser.add_argument("--mode", choices=["full", "quick", "true"], default="full")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    from pyodm import Node

    root = Path(tempfile.mkdtemp(prefix="aeromap-serve-bench-"))
    rows = []
    try:
        with ServerProcess(root / "data") as server:
            node = Node("127.0.0.1", server.port)
            for r in range(args.rounds):
                order = [("command", by_command), ("server", by_server)]
                results = {}
                for name, run in order if r % 2 == 0 else order[::-1]:
                    results[name] = run(*((node,) if name == "server" else ()), args.images, root / name, args.mode)
                results["same_pixels"] = same_pixels(results["command"].pop("ortho"), results["server"].pop("ortho"))
                rows.append(results)
                print(json.dumps(results, default=lambda v: round(v, 2)))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    median = {k: float(np.median([row[side][k] for row in rows])) for side in ("command", "server")
              for k in rows[0][side]}
    cmd_map, cmd_tiles, wall = median["map_s"], median["map_tiles_s"], median["wall_s"]
    print(f"\n{args.images.name}, {args.mode} mode, median of {args.rounds} rounds (2 cores):")
    print(f"  aeromap map              {cmd_map:7.1f} s")
    print(f"  aeromap map + tiles      {cmd_tiles:7.1f} s")
    print(f"  PyODM → aeromap serve    {wall:7.1f} s  (upload {median['upload_s']:.1f} s, processing "
          f"{median['processing_s']:.1f} s, download {median['download_s']:.1f} s)")
    overhead = [row["server"]["wall_s"] / row["command"]["map_s"] - 1 for row in rows]
    print(f"  overhead against the map alone, per round: {', '.join(f'{100 * o:+.1f} %' for o in overhead)}; "
          f"median {100 * float(np.median(overhead)):+.1f} %")
    fastest = min(r["server"]["wall_s"] for r in rows) / min(r["command"]["map_s"] for r in rows) - 1
    print(f"  fastest against fastest (the least disturbed rounds): {100 * fastest:+.1f} %")
    print(f"  against map + tiles: {100 * (wall / cmd_tiles - 1):+.1f} %;  "
          f"same orthophoto every round: {all(r['same_pixels'] for r in rows)}")
    if args.json:
        args.json.write_text(json.dumps({"rounds": rows, "median": median}, default=str, indent=1))


if __name__ == "__main__":
    main()
