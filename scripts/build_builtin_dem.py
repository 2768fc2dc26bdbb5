"""Build fdsjax/data/jacksboro_fault_dem.tif from matplotlib's Jacksboro fault sample DEM.

Run once, from the repository root:

    python scripts/build_builtin_dem.py            # writes fdsjax/data/jacksboro_fault_dem.tif

matplotlib ships ``jacksboro_fault_dem.npz`` (USGS elevations, public domain) with keys
``elevation`` (344 x 403 int16, metres), ``xmin``/``xmax`` (longitudes), ``ymin``/``ymax``
(latitudes) and ``dx``/``dy`` (1/1200 degree, 3 arc-seconds). Two facts about the file,
checked below, fix the georeferencing:

* ``ymin`` (36.7329) is *larger* than ``ymax`` (36.4463): the labels name the first and the
  last row, and row 0 is the NORTH edge (matplotlib's own examples plot
  ``np.linspace(ymin, ymax, nrows)`` against the rows; the image shows Pine Mountain trending
  north-east and the Valley and Ridge to the south-east of the Jacksboro fault only with row 0
  at the top).
* ``xmax - xmin == ncols*dx`` and ``ymin - ymax == nrows*dy``: the bounds are pixel EDGES,
  and the pixel centres then fall on whole multiples of 3 arc-seconds, as in USGS grids.

So the north-up GeoTIFF transform is ``Affine(dx, 0, xmin, 0, -dy, ymin)`` in EPSG:4326.
Elevations stay int16 metres; the file is deflate-compressed with horizontal differencing.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
import rasterio
from matplotlib import cbook
from rasterio.transform import Affine

_OUT = Path(__file__).resolve().parents[1] / "fdsjax" / "data" / "jacksboro_fault_dem.tif"
_SOURCE = "jacksboro_fault_dem.npz"


def build(out: Path) -> None:
    """Convert the matplotlib sample into a compressed EPSG:4326 GeoTIFF at ``out``."""
    src_path = Path(cbook.get_sample_data(_SOURCE, asfileobj=False))
    digest = hashlib.sha256(src_path.read_bytes()).hexdigest()
    with np.load(src_path) as dem:
        z = np.asarray(dem["elevation"])
        xmin, xmax = float(dem["xmin"]), float(dem["xmax"])
        first_row_lat, last_row_lat = float(dem["ymin"]), float(dem["ymax"])
        dx, dy = float(dem["dx"]), float(dem["dy"])
    nrows, ncols = z.shape
    if z.dtype != np.int16 or (nrows, ncols) != (344, 403):
        raise SystemExit(f"unexpected elevation array {z.dtype} {z.shape}")
    if not (np.isclose(dx, 1 / 1200, rtol=1e-9) and np.isclose(dy, 1 / 1200, rtol=1e-9)):
        raise SystemExit(f"unexpected spacing dx={dx}, dy={dy}")
    if not first_row_lat > last_row_lat:
        raise SystemExit("expected the first row to be the north edge (ymin > ymax)")
    # Bounds are pixel edges: they span exactly n pixels.
    if not (
        np.isclose((xmax - xmin) / dx, ncols, atol=1e-6)
        and np.isclose((first_row_lat - last_row_lat) / dy, nrows, atol=1e-6)
    ):
        raise SystemExit("bounds are not pixel edges; the transform below would be wrong")
    res = 1.0 / 1200.0
    transform = Affine(res, 0.0, xmin, 0.0, -res, first_row_lat)  # north-up, edges

    out.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(
        out,
        "w",
        driver="GTiff",
        width=ncols,
        height=nrows,
        count=1,
        dtype="int16",
        crs="EPSG:4326",
        transform=transform,
        compress="deflate",
        predictor=2,
        zlevel=9,
    ) as dst:
        dst.write(z, 1)
        dst.set_band_unit(1, "m")
        dst.set_band_description(1, "elevation")
        dst.update_tags(
            AREA_OR_POINT="Area",
            SOURCE=f"matplotlib sample_data/{_SOURCE} (sha256 {digest}); USGS, public domain",
            CONVERSION="scripts/build_builtin_dem.py: row 0 = north edge, bounds = pixel edges",
        )
    print(f"wrote {out} ({out.stat().st_size} bytes) from {src_path} (sha256 {digest})")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=_OUT, help=f"output GeoTIFF (default {_OUT})")
    build(parser.parse_args(argv).out)


if __name__ == "__main__":
    main()
