"""Terrain: a DEM raster as a regular height grid with a differentiable bilinear lookup.

Host side (this module's classmethods and ``to_geotiff``) reads and writes rasters with
rasterio and never runs under jit. Device side is :meth:`Terrain.height`, a pure function of
the grid leaves and the query points, usable under ``jit``, ``vmap`` and ``grad``.

The paper (Sec. 3.1, "Environment Modeling"; Algorithm 2 line 1, "choose a simulated
Terrain") reads a USGS 1:24,000 DEM as its terrain obstacle. Any raster that rasterio reads
works here, USGS ASCII DEM (``.dem``) included.

Conventions (every reader of a ``Terrain`` relies on them):

* **Grid nodes are pixel centres** (pixel-is-area): node ``(i, j)`` is the centre of a raster
  pixel. ``z[i, j]`` is the height at ``x = x0 + j*dx``, ``y = y0 + i*dy``; row ``i`` grows
  **south to north** (the raster's north-up rows are flipped), column ``j`` west to east.
* **Local frame.** A raster in a projected CRS maps to ``x = (X - X_min)*k*s_x/unit_m``,
  ``y = (Y - Y_min)*k*s_y/unit_m``, where ``X_min, Y_min`` is the south-west pixel centre,
  ``k`` is the CRS's linear unit in metres (1 for metres, 0.3048 for feet) and ``s_x, s_y``
  the CRS's point scale at the raster's centre along X and Y (ground metres per CRS metre,
  by great-circle distances on the sphere of radius ``R`` below, `ground_scale`) when either
  is more than `TRUE_SCALE_TOL` off 1, else 1: so a Web Mercator (EPSG:3857) raster, whose
  metres are ``1/cos(lat)`` ground metres, is planned in ground units at its centre, while
  UTM and other true-scale CRSs keep their own metres; ``x0 = y0 = 0``. A geographic raster (degrees) maps by the equirectangular projection about
  its centre latitude ``lat0`` (mean of the southernmost and northernmost pixel-centre
  latitudes): ``x = (lon - lon_min)*cos(lat0)*R*pi/180/unit_m``,
  ``y = (lat - lat_min)*R*pi/180/unit_m`` with ``R = 6371008.8`` m (the IUGG mean radius).
  A raster without a CRS has its transform's units taken as **metres**.
* **Heights** are taken as metres (or the band's declared unit when it is a foot unit), and
  divided by ``unit_m`` like the horizontal coordinates, so ``z`` is in scenario units.
* ``unit`` is ``"m"`` (``unit_m = 1``) or ``"km"`` (``unit_m = 1000``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import warnings
from importlib import resources
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._xla import clip, host_put

__all__ = ["EARTH_RADIUS_M", "FILL_WARN_CELLS", "HEIGHT_UNITS", "LARGE_RASTER_CELLS",
           "MAX_ABS_HEIGHT_M", "NODATA_SENTINELS", "TRUE_SCALE_TOL", "GeoRef",
           "Terrain", "TerrainError", "TerrainWarning", "ground_scale", "normalise_lon",
           "raster_frame"]

#: Mean Earth radius (IUGG), metres; the sphere of the equirectangular local frame.
EARTH_RADIUS_M = 6371008.8

#: A projected CRS whose point scale at the raster's centre is off 1 by more than this (on
#: the sphere) has its local frame scaled to ground units (module docstring). UTM is within
#: 0.1 % of 1 (0.6 % on the sphere at the equator); Web Mercator is 1/cos(lat) off.
TRUE_SCALE_TOL = 0.01

_UNIT_M = {"m": 1.0, "km": 1000.0}

# Band unit strings GDAL drivers report for heights; anything unlisted is taken as metres.
_FOOT = 0.3048
_US_FOOT = 1200.0 / 3937.0
_HEIGHT_UNIT_M: dict[str, float] = {
    "": 1.0,
    "m": 1.0,
    "metre": 1.0,
    "meter": 1.0,
    "metres": 1.0,
    "meters": 1.0,
    "km": 1000.0,
    "kilometre": 1000.0,
    "kilometer": 1000.0,
    "ft": _FOOT,
    "foot": _FOOT,
    "feet": _FOOT,
    "international foot": _FOOT,
    "us-ft": _US_FOOT,
    "ftus": _US_FOOT,
    "us survey foot": _US_FOOT,
    "foot_us": _US_FOOT,
}
#: ``height_unit`` choices of `Terrain.from_raster` (and ``terrain.height_unit``), short names.
HEIGHT_UNITS = ("m", "km", "ft", "us-ft")

# Tags that mark a file written by Terrain.to_geotiff (its transform is in local units).
_TAG_FORMAT = "FDSJAX_TERRAIN"
_TAG_GRID = "FDSJAX_GRID"
_TAG_GEOREF = "FDSJAX_GEOREF"
_TAG_UNIT = "FDSJAX_UNIT"
_FORMAT_VERSION = "1"

_BUILTIN_NAME = "jacksboro_fault_dem.tif"


class TerrainError(ValueError):
    """Bad terrain input: an unreadable raster, nodata, a rotated grid, a bad argument."""


class TerrainWarning(UserWarning):
    """A raster read with a guess the user should know of (`Terrain.from_raster` warns with
    it; a scenario lists it among its warnings)."""


#: Values DEM tools write for "no data" (GDAL/ArcGIS -9999, SRTM's int16 -32768, -32767,
#: float32's lowest): in a raster that declares no nodata value (no mask either), cells
#: holding exactly one of them, or beyond +-1e30, are nodata too (a TerrainWarning says so).
#: Read as heights they are pits 10 to 3e35 km deep: no route can follow them.
NODATA_SENTINELS = (-9999.0, -99999.0, -999999.0, -32767.0, -32768.0,
                    float(np.finfo(np.float32).min))
_SENTINEL_ABS = 1e30

#: A filled nodata hole reaching farther than this many cells from a valid cell earns a
#: `TerrainWarning` (its heights are copies of the hole's rim, not the ground's): a
#: void of a few cells (SRTM's) is filled quietly, a region across a route is not.
FILL_WARN_CELLS = 5.0

#: A raster of more cells than this earns a `TerrainWarning`: loading, the checks and the
#: polish grow with it (round 13: a 10000 x 10000 raster loaded in 27 CPU-s, and a 2-UAV plan
#: had not finished in 15 minutes on the shared machine), and no route needs 10 m cells over
#: 100 km.
LARGE_RASTER_CELLS = 25_000_000

#: Heights beyond this many metres from sea level (after the band's unit) are refused: no
#: terrain has them (Earth's span is -11 to 9 km), and float32 geometry breaks on them.
MAX_ABS_HEIGHT_M = 1e6


def _unit_m(unit: str, name: str = "unit") -> float:
    if unit not in _UNIT_M:
        raise TerrainError(f"{name} must be one of {sorted(_UNIT_M)}, got {unit!r}")
    return _UNIT_M[unit]


def _finite_float(value: Any, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise TerrainError(f"{name} must be a real number, got {value!r}") from err
    if not math.isfinite(out):
        raise TerrainError(f"{name} must be finite, got {out}")
    return out


def _interval(value: Any, name: str, n: int) -> tuple[float, ...]:
    """Validate ``n`` finite numbers in pairs ``(lo, hi)`` with ``lo < hi``."""
    try:
        items = tuple(value)
    except TypeError as err:
        raise TerrainError(f"{name} must be a sequence of {n} numbers, got {value!r}") from err
    if len(items) != n:
        raise TerrainError(f"{name} must have {n} numbers, got {len(items)}")
    out = tuple(_finite_float(v, f"{name}[{k}]") for k, v in enumerate(items))
    for k in range(0, n, 2):
        if not out[k] < out[k + 1]:
            raise TerrainError(f"{name}: need {name}[{k}] < {name}[{k + 1}], got {out}")
    return out


# ----------------------------------------------------------------------------- GeoRef


def ground_scale(to_lonlat, centre, step: float, unit_m: float) -> np.ndarray | None:
    """Ground length (great circle on the sphere of radius `EARTH_RADIUS_M`) of one unit of a
    plane frame along its x and y axes at `centre`, by centred differences ``centre ± step/2``.

    Args:
        to_lonlat: maps frame points ``[n, 2]`` to ``(lon, lat)`` degrees ``[n, 2]``.
        centre: ``(x, y)`` in the frame; step: the difference's length in frame units;
        unit_m: metres per frame unit.

    Returns:
        ``[s_x, s_y]`` (1 where the frame is true to scale), or None where the frame cannot
        be mapped to finite lon/lat there.
    """
    c = np.asarray(centre, np.float64)
    h = 0.5 * step
    pts = np.array([c - [h, 0.0], c + [h, 0.0], c - [0.0, h], c + [0.0, h]])
    try:
        ll = np.radians(np.asarray(to_lonlat(pts), np.float64))
    except Exception:  # noqa: BLE001  (PROJ refusing a point: no scale to measure)
        return None
    lon, lat = ll[:, 0], ll[:, 1]
    a = (np.sin((lat[1::2] - lat[::2]) / 2) ** 2
         + np.cos(lat[::2]) * np.cos(lat[1::2]) * np.sin((lon[1::2] - lon[::2]) / 2) ** 2)
    scale = 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0))) / (step * unit_m)
    return scale if np.all(np.isfinite(scale)) and np.all(scale > 0) else None


def _crs_to_lonlat(crs):
    def f(XY):
        from rasterio.warp import transform

        lon, lat = transform(crs, "EPSG:4326", XY[:, 0], XY[:, 1])
        return np.stack([np.asarray(lon), np.asarray(lat)], axis=-1)
    return f


def normalise_lon(lon: ArrayLike) -> np.ndarray:
    """Longitudes (degrees) wrapped into [-180, 180)."""
    return (np.asarray(lon, dtype=np.float64) + 180.0) % 360.0 - 180.0


@dataclasses.dataclass(frozen=True)
class GeoRef:
    """How the local frame maps back to the source raster's CRS (host metadata, hashable).

    ``local_to_crs = (a, b, c, d, e, f)`` is always an affine map from local scenario
    coordinates ``(x, y)`` to raster-CRS coordinates ``(X, Y)``::

        X = a*x + b*y + c
        Y = d*x + e*y + f

    For a projected CRS, ``X, Y`` are in the CRS's own linear unit (metres, feet...). For a
    geographic CRS (``geographic=True``) they are ``(lon, lat)`` in degrees, and the affine is
    the *exact* inverse of the equirectangular local map (which is itself affine in lon/lat).
    ``fit_box`` and unit changes are composed into the affine, so it stays exact.

    Attributes:
        crs_wkt: WKT of the raster's CRS; ``""`` when the raster had none (then ``X, Y`` are
            the raster's transform coordinates, taken as metres).
        local_to_crs: the six affine coefficients above, Python floats.
        geographic: whether the CRS is geographic (degrees).
    """

    crs_wkt: str
    local_to_crs: tuple[float, float, float, float, float, float]
    geographic: bool

    def __post_init__(self):
        coeffs = tuple(_finite_float(v, "GeoRef.local_to_crs") for v in self.local_to_crs)
        if len(coeffs) != 6:
            raise TerrainError(f"GeoRef.local_to_crs needs 6 coefficients, got {len(coeffs)}")
        a, b, _, d, e, _ = coeffs
        if a * e - b * d == 0.0:
            raise TerrainError("GeoRef.local_to_crs is singular (a*e - b*d == 0)")
        object.__setattr__(self, "local_to_crs", coeffs)
        object.__setattr__(self, "crs_wkt", str(self.crs_wkt))
        object.__setattr__(self, "geographic", bool(self.geographic))

    def then_local(self, sx: float, tx: float, sy: float, ty: float) -> GeoRef:
        """The GeoRef after the local frame is remapped by ``x' = sx*x + tx, y' = sy*y + ty``."""
        a, b, c, d, e, f = self.local_to_crs
        # x = (x' - tx)/sx, so X = a/sx*x' + b/sy*y' + (c - a*tx/sx - b*ty/sy).
        return GeoRef(
            self.crs_wkt,
            (
                a / sx,
                b / sy,
                c - a * tx / sx - b * ty / sy,
                d / sx,
                e / sy,
                f - d * tx / sx - e * ty / sy,
            ),
            self.geographic,
        )

    def local_to_crs_xy(self, xy: ArrayLike) -> np.ndarray:
        """Map local points ``[..., 2]`` to raster-CRS coordinates ``[..., 2]`` (float64)."""
        xy = np.asarray(xy, dtype=np.float64)
        a, b, c, d, e, f = self.local_to_crs
        x, y = xy[..., 0], xy[..., 1]
        return np.stack([a * x + b * y + c, d * x + e * y + f], axis=-1)

    def crs_xy_to_local(self, XY: ArrayLike) -> np.ndarray:
        """Inverse of :meth:`local_to_crs_xy`."""
        XY = np.asarray(XY, dtype=np.float64)
        a, b, c, d, e, f = self.local_to_crs
        det = a * e - b * d
        X, Y = XY[..., 0] - c, XY[..., 1] - f
        return np.stack([(e * X - b * Y) / det, (a * Y - d * X) / det], axis=-1)

    def _crs(self):
        if not self.crs_wkt:
            raise TerrainError("this terrain has no CRS, so it cannot be mapped to lon/lat")
        from rasterio.crs import CRS

        return CRS.from_wkt(self.crs_wkt)

    def _is_wgs84_lonlat(self, crs) -> bool:
        return self.geographic and crs.to_epsg() == 4326

    def local_to_lonlat(self, xy: ArrayLike) -> np.ndarray:
        """Map local points ``[..., 2]`` to WGS 84 ``(lon, lat)`` degrees ``[..., 2]``.

        For an EPSG:4326 raster this is the exact inverse of the equirectangular local map;
        for any other CRS the CRS coordinates go through ``rasterio.warp.transform``.

        Raises:
            TerrainError: the terrain has no CRS.
        """
        XY = self.local_to_crs_xy(xy)
        crs = self._crs()
        if self._is_wgs84_lonlat(crs):
            out = XY
        else:
            from rasterio.warp import transform

            flat = XY.reshape(-1, 2)
            lon, lat = transform(crs, "EPSG:4326", flat[:, 0], flat[:, 1])
            out = np.stack([np.asarray(lon), np.asarray(lat)], axis=-1).reshape(XY.shape)
        # A raster in 0..360 longitudes (or crossing the antimeridian) still yields [-180, 180).
        return np.stack([normalise_lon(out[..., 0]), out[..., 1]], axis=-1)

    def lonlat_to_local(self, lonlat: ArrayLike) -> np.ndarray:
        """Inverse of :meth:`local_to_lonlat`: WGS 84 ``(lon, lat)`` ``[..., 2]`` to local."""
        lonlat = np.asarray(lonlat, dtype=np.float64)
        crs = self._crs()
        if self._is_wgs84_lonlat(crs):
            # The raster may number longitudes 0..360 or past 180: take the turn of each
            # longitude nearest the frame's origin.
            lon0 = self.local_to_crs[2]
            lon = lonlat[..., 0] + 360.0 * np.round((lon0 - lonlat[..., 0]) / 360.0)
            return self.crs_xy_to_local(np.stack([lon, lonlat[..., 1]], axis=-1))
        from rasterio.warp import transform

        flat = lonlat.reshape(-1, 2)
        X, Y = transform("EPSG:4326", crs, flat[:, 0], flat[:, 1])
        XY = np.stack([np.asarray(X), np.asarray(Y)], axis=-1).reshape(lonlat.shape)
        return self.crs_xy_to_local(XY)

    def to_json(self) -> str:
        return json.dumps(
            {
                "crs_wkt": self.crs_wkt,
                "local_to_crs": list(self.local_to_crs),
                "geographic": self.geographic,
            }
        )

    @classmethod
    def from_json(cls, text: str) -> GeoRef | None:
        data = json.loads(text)
        if data is None:
            return None
        return cls(str(data["crs_wkt"]), tuple(data["local_to_crs"]), bool(data["geographic"]))


# ---------------------------------------------------------------------------- Terrain


class Terrain(eqx.Module):
    """A regular height grid in scenario units with a bilinear, differentiable lookup.

    ``z[i, j]`` is the height at ``(x0 + j*dx, y0 + i*dy)``; rows run south to north. The
    scalars are float32 array leaves, so a ``Terrain`` can be passed through ``jit`` and
    differentiated; ``georef`` is static host metadata (see :class:`GeoRef`).

    Build one with :meth:`from_raster`, :meth:`builtin`, :meth:`from_array` or :meth:`flat`
    (these validate on the host); the plain constructor does not validate.
    """

    z: Float[Array, "ny nx"]
    x0: Float[Array, ""]
    y0: Float[Array, ""]
    dx: Float[Array, ""]
    dy: Float[Array, ""]
    georef: GeoRef | None = eqx.field(static=True, default=None)

    # ------------------------------------------------------------------ device side

    def height(self, xy: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch"]:
        """Bilinear terrain height at points ``xy[..., :2] = (x, y)``, clamped at the edges.

        Only ``xy[..., 0]`` and ``xy[..., 1]`` are read, so 3-D points ``(x, y, z)`` work too.
        Points outside the grid take the value at the nearest edge point (their gradient
        across the edge is zero). Gradients w.r.t. ``xy`` and ``z`` are finite everywhere,
        grid nodes included (there the one-sided derivative of the cell above/right is used).
        Pure JAX: works under ``jit``, ``vmap`` and ``grad``; any batch shape.

        Args:
            xy: query points, last axis ``(x, y)`` in scenario units.

        Returns:
            heights ``[*batch]`` in scenario units.
        """
        xy = jnp.asarray(xy)
        ny, nx = self.z.shape
        # One reciprocal per call, not a division per point (several multiplications' cost).
        fx = clip((xy[..., 0] - self.x0) * (1.0 / self.dx), 0.0, nx - 1)
        fy = clip((xy[..., 1] - self.y0) * (1.0 / self.dy), 0.0, ny - 1)
        # The floor index stops at n-2 so the last node is reached with weight 1, not by
        # reading past the grid.
        j0 = clip(jnp.floor(fx), 0, nx - 2).astype(jnp.int32)
        i0 = clip(jnp.floor(fy), 0, ny - 2).astype(jnp.int32)
        tx = fx - j0
        ty = fy - i0
        # One flat index into the raveled grid: four 1-D gathers are several times cheaper
        # on CPU than 2-D ones (XLA emits a plain indexed load per element), same values.
        flat = self.z.reshape(-1)
        k = i0 * nx + j0
        z00 = flat[k]
        z01 = flat[k + 1]
        z10 = flat[k + nx]
        z11 = flat[k + nx + 1]
        south = z00 + tx * (z01 - z00)
        north = z10 + tx * (z11 - z10)
        return south + ty * (north - south)

    # -------------------------------------------------------------------- host side

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return tuple(self.z.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the grid nodes, host floats."""
        ny, nx = self.z.shape
        x0, y0, dx, dy = (float(v) for v in (self.x0, self.y0, self.dx, self.dy))
        return (x0, x0 + (nx - 1) * dx, y0, y0 + (ny - 1) * dy)

    def xs(self) -> np.ndarray:
        """Node x coordinates ``[nx]`` (host, float64)."""
        return float(self.x0) + np.arange(self.z.shape[1]) * float(self.dx)

    def ys(self) -> np.ndarray:
        """Node y coordinates ``[ny]`` (host, float64), south to north."""
        return float(self.y0) + np.arange(self.z.shape[0]) * float(self.dy)

    @classmethod
    def from_array(
        cls,
        z: Float[ArrayLike, "ny nx"],
        *,
        x0: float = 0.0,
        y0: float = 0.0,
        dx: float = 1.0,
        dy: float = 1.0,
        georef: GeoRef | None = None,
    ) -> Terrain:
        """A terrain from a height array whose row ``i`` is ``y = y0 + i*dy`` (south first).

        Args:
            z: heights ``[ny, nx]``, at least 2x2, finite.
            x0, y0: coordinates of node ``(0, 0)``.
            dx, dy: node spacing, > 0.
            georef: optional geo-reference of the local frame.

        Raises:
            TerrainError: any argument is invalid (the message names it).
        """
        try:
            z_host = np.asarray(z, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise TerrainError(f"z must be a numeric array: {err}") from err
        if z_host.ndim != 2:
            raise TerrainError(f"z must be 2-D [ny, nx], got shape {z_host.shape}")
        if z_host.shape[0] < 2 or z_host.shape[1] < 2:
            raise TerrainError(f"z must be at least 2x2, got shape {z_host.shape}")
        with np.errstate(over="ignore"):  # overflow is reported below as non-finite
            z32 = z_host.astype(np.float32)
        if not np.all(np.isfinite(z32)):
            bad = int(np.count_nonzero(~np.isfinite(z32)))
            raise TerrainError(f"z has {bad} non-finite value(s) (NaN, inf or float32 overflow)")
        scalars = {}
        for name, value in (("x0", x0), ("y0", y0), ("dx", dx), ("dy", dy)):
            v = _finite_float(value, name)
            if name in ("dx", "dy") and not np.float32(v) > 0:
                raise TerrainError(f"{name} must be > 0, got {v}")
            scalars[name] = host_put(v, jnp.float32)
        if georef is not None and not isinstance(georef, GeoRef):
            raise TerrainError(f"georef must be a GeoRef or None, got {type(georef).__name__}")
        return cls(z=host_put(z32), georef=georef, **scalars)

    @classmethod
    def flat(
        cls,
        height: float = 0.0,
        *,
        box: tuple[float, float, float, float] = (0.0, 100.0, 0.0, 100.0),
        n: int = 8,
    ) -> Terrain:
        """A constant-height terrain over ``box = (xmin, xmax, ymin, ymax)`` with ``n x n`` nodes."""
        xmin, xmax, ymin, ymax = _interval(box, "box", 4)
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise TerrainError(f"n must be an integer >= 2, got {n!r}")
        h = _finite_float(height, "height")
        return cls.from_array(
            np.full((int(n), int(n)), h),
            x0=xmin,
            y0=ymin,
            dx=(xmax - xmin) / (n - 1),
            dy=(ymax - ymin) / (n - 1),
        )

    @classmethod
    def builtin(
        cls,
        *,
        unit: str = "km",
        fit_box: tuple[float, float, float, float] | None = None,
        height_range: tuple[float, float] | None = None,
    ) -> Terrain:
        """The shipped DEM: USGS 3 arc-second elevations around the Jacksboro fault, Tennessee.

        344 x 403 nodes, lon -84.4133..-84.0783, lat 36.4467..36.7325 (pixel centres), about
        29.9 km x 31.8 km, heights 236..1076 m. See ``fdsjax/data/PROVENANCE.md``.

        Args:
            unit, fit_box, height_range: as in :meth:`from_raster`.
        """
        ref = resources.files("fdsjax").joinpath("data", _BUILTIN_NAME)
        with resources.as_file(ref) as path:
            return cls.from_raster(path, unit=unit, fit_box=fit_box, height_range=height_range)

    @classmethod
    def from_raster(
        cls,
        path: str | os.PathLike,
        *,
        unit: str | None = None,
        fit_box: tuple[float, float, float, float] | None = None,
        height_range: tuple[float, float] | None = None,
        nodata: str = "fill",
        height_unit: str | None = None,
        window: tuple[float, float, float, float] | None = None,
        resample: int = 1,
    ) -> Terrain:
        """Read band 1 of any raster rasterio reads (GeoTIFF, USGS ASCII DEM, ...) on the host.

        The raster is mapped to the local frame described in the module docstring (pixel
        centres are nodes, rows flipped to south-to-north). A file written by
        :meth:`to_geotiff` is recognised by its tags and read back as exactly the grid that
        was written (its transform is already in local units).

        Args:
            path: raster file.
            unit: scenario length unit, ``"m"`` or ``"km"``. ``None`` (default) means
                ``"km"`` for an ordinary raster, and the file's own unit for a file written by
                :meth:`to_geotiff` (so it reads back unchanged). Naming a unit for such a file
                converts from its recorded unit; if it recorded none, ``unit`` is ignored.
            fit_box: ``(xmin, xmax, ymin, ymax)``: after the local mapping, rescale x and y
                linearly (each on its own) so the nodes span exactly this box; the GeoRef
                is composed with the rescale, so it still maps to the raster CRS.
            height_range: ``(lo, hi)``: rescale heights linearly so min -> lo, max -> hi.
            nodata: ``"fill"`` replaces nodata / NaN cells by the nearest valid cell's value
                (Euclidean distance in map units); ``"error"`` raises. An all-nodata raster
                always raises. A raster that declares no nodata value has its cells of a
                usual nodata value (`NODATA_SENTINELS`) taken as nodata, with a
                `TerrainWarning`.
            height_unit: the unit of the raster's heights, one of `HEIGHT_UNITS` (``"m"``,
                ``"ft"``, ``"us-ft"``, ...); ``None`` (default) takes the band's declared unit,
                else metres (with a `TerrainWarning` where the CRS is in feet: such DEMs
                often have heights in feet too).
            window: ``(xmin, xmax, ymin, ymax)`` in the local frame (``unit``): read only the
                pixels whose centres cover it, one more on each side, clipped to the raster
                (a rasterio windowed read). The local frame stays the whole raster's (the
                grid's first node at ``x0, y0`` off its origin, the same `GeoRef`), so every
                height inside the window is the whole raster's; nodata is filled as the
                whole raster fills it (from beyond the window's edge where that is nearer,
                `_fill_window`; with ``resample`` > 1 from the window's own cells). Not with ``fit_box``, ``height_range`` (they need
                the whole raster) or a file written by :meth:`to_geotiff`.
            resample: an integer f >= 1: the grid's cells are blocks of f x f raster pixels
                (of the window, from its north-west corner), each node at its block's
                centre and the highest valid height within f + 1/2 pixels of it along each
                axis, so the coarse grid's bilinear ground is nowhere under the raster's own
                (`_block_max`); a block of nodata only is nodata. 1: as read.

        Raises:
            TerrainError: unreadable or missing file (with rasterio's message), nodata under
                ``nodata="error"``, all nodata, a rotated or sheared transform, an unsupported
                CRS, or a bad argument.
        """
        if unit is not None:
            _unit_m(unit)
        if nodata not in ("fill", "error"):
            raise TerrainError(f"nodata must be 'fill' or 'error', got {nodata!r}")
        if height_unit is not None and height_unit not in _HEIGHT_UNIT_M:
            raise TerrainError(f"height_unit must be one of {', '.join(map(repr, HEIGHT_UNITS))}, "
                               f"got {height_unit!r}")
        box = None if fit_box is None else _interval(fit_box, "fit_box", 4)
        hrange = None if height_range is None else _interval(height_range, "height_range", 2)

        if window is not None:
            win_box = _interval(window, "window", 4)
            if box is not None or hrange is not None:
                raise TerrainError("window cannot be combined with fit_box or height_range "
                                   "(they rescale by the whole raster)")
        if isinstance(resample, bool) or not isinstance(resample, (int, np.integer)) or resample < 1:
            raise TerrainError(f"resample must be an integer >= 1, got {resample!r}")
        raw = _read_band(path, None if window is None else (
            lambda meta: _pixel_window(meta, win_box, unit, path, block=int(resample))))
        if resample > 1:
            if raw["tags"].get(_TAG_FORMAT):
                raise TerrainError(f"terrain raster {os.fspath(path)!r}: a file written by "
                                   "fdsjax is read as written, not resampled")
            raw = _block_max(raw, int(resample))
        if height_unit is not None:
            raw["height_unit"] = height_unit
        elif raw["height_unit"] not in _HEIGHT_UNIT_M:
            warnings.warn(TerrainWarning(
                f"terrain raster {os.fspath(path)!r}: height unit {raw['height_unit']!r} is not "
                f"known, heights read as metres; set terrain.height_unit (one of "
                f"{', '.join(HEIGHT_UNITS)}) to say otherwise"), stacklevel=2)
        elif (not raw["height_unit"] and raw["crs"] is not None and raw["crs"].is_projected
              and not raw["tags"].get(_TAG_FORMAT)
              and any(w in (raw["crs"].linear_units or "").lower() for w in ("foot", "feet", "ft"))):
            warnings.warn(TerrainWarning(
                f"terrain raster {os.fspath(path)!r}: its CRS is in {raw['crs'].linear_units} and "
                "its band declares no height unit, so heights are read as metres; if they are "
                "feet, set terrain.height_unit = 'ft' (or 'us-ft')"), stacklevel=2)
        n_cells = int(np.prod(np.shape(raw["band"])))
        if n_cells > LARGE_RASTER_CELLS:
            ny_r, nx_r = np.shape(raw["band"])
            what = (f"terrain raster {os.fspath(path)!r} has" if raw["window"] is None else
                    f"the window of terrain raster {os.fspath(path)!r} the scenario needs has")
            warnings.warn(TerrainWarning(
                f"{what} {n_cells:.3g} cells ({nx_r} x {ny_r}): loading and planning slow "
                "down with the grid's size (10^8 cells: minutes to load, a small plan not done "
                "in 15); plan on a coarser grid: terrain.resample = 3 (cells of 3 x 3 pixels, "
                "each the highest of them; or gdalwarp -tr), or crop it to the mission area "
                "(gdal_translate -projwin)"), stacklevel=2)
        if raw["sentinels"]:
            found = ", ".join(f"{v:.8g} in {c} cell(s)" for v, c in raw["sentinels"].items())
            warnings.warn(TerrainWarning(
                f"terrain raster {os.fspath(path)!r} declares no nodata value but holds {found}: "
                f"taken as nodata ({'filled from the nearest valid cell' if nodata == 'fill' else 'refused'}); "
                "declare the nodata value in the file (gdal_edit.py -a_nodata) to say so"),
                stacklevel=2)
        if (raw["window"] is not None and resample == 1 and nodata == "fill"
                and raw["invalid"].any()):
            band = _fill_window(path, raw)  # from beyond the window's edge too
        else:
            band = _handle_nodata(raw["band"], raw["invalid"], raw["res"], path, nodata)
        h_m = float(np.max(np.abs(band))) * _HEIGHT_UNIT_M.get(raw["height_unit"], 1.0)
        if h_m > MAX_ABS_HEIGHT_M:
            raise TerrainError(
                f"terrain raster {os.fspath(path)!r} has heights up to {h_m:.4g} m from sea "
                f"level (more than {MAX_ABS_HEIGHT_M:g} m): not a terrain's; an undeclared "
                "nodata value (declare it: gdal_edit.py -a_nodata) or a wrong height unit?")
        grid = _local_grid(raw, band, unit, path)

        z, x0, y0, dx, dy, georef = (grid[k] for k in ("z", "x0", "y0", "dx", "dy", "georef"))
        ny, nx = z.shape
        if box is not None:
            sx = (box[1] - box[0]) / ((nx - 1) * dx)
            sy = (box[3] - box[2]) / ((ny - 1) * dy)
            tx, ty = box[0] - sx * x0, box[2] - sy * y0
            if georef is not None:
                georef = georef.then_local(sx, tx, sy, ty)
            x0, y0 = box[0], box[2]
            dx, dy = (box[1] - box[0]) / (nx - 1), (box[3] - box[2]) / (ny - 1)
        if hrange is not None:
            zmin, zmax = float(z.min()), float(z.max())
            if zmax == zmin:
                raise TerrainError(
                    f"height_range: raster {os.fspath(path)!r} is flat (all heights {zmin}), "
                    "so it cannot be rescaled"
                )
            lo, hi = hrange
            z = np.clip(lo + (z - zmin) * ((hi - lo) / (zmax - zmin)), lo, hi)
        return cls.from_array(z, x0=x0, y0=y0, dx=dx, dy=dy, georef=georef)

    def to_geotiff(self, path: str | os.PathLike, *, unit: str | None = None) -> None:
        """Write the grid as a float32 GeoTIFF in scenario units, in the local frame.

        The file is north-up (rows flipped back), its transform is in local units
        (top-left pixel corner ``(x0 - dx/2, y0 + (ny - 1/2)*dy)``, pixel size ``dx, dy``) and
        it has no CRS. Tags hold what GIS tools cannot: ``FDSJAX_TERRAIN`` (format version),
        ``FDSJAX_GRID`` (JSON ``x0, y0, dx, dy`` as exact float32 values), ``FDSJAX_GEOREF``
        (JSON of :class:`GeoRef` or ``null``) and ``FDSJAX_UNIT`` (``unit`` or ``""``).
        ``Terrain.from_raster(path)`` reads back identical ``z, x0, y0, dx, dy`` and georef.

        Args:
            path: output file (overwritten).
            unit: the scenario unit the grid is in, recorded for readers; optional.

        Raises:
            TerrainError: the file cannot be written, or ``unit`` is invalid.
        """
        if unit is not None:
            _unit_m(unit)
        import rasterio
        from rasterio.errors import RasterioError
        from rasterio.transform import Affine

        z = np.asarray(self.z, dtype=np.float32)[::-1]
        ny, nx = z.shape
        x0, y0, dx, dy = (float(np.float32(v)) for v in (self.x0, self.y0, self.dx, self.dy))
        transform = Affine(dx, 0.0, x0 - 0.5 * dx, 0.0, -dy, y0 + (ny - 0.5) * dy)
        tags = {
            _TAG_FORMAT: _FORMAT_VERSION,
            _TAG_GRID: json.dumps({"x0": x0, "y0": y0, "dx": dx, "dy": dy}),
            _TAG_GEOREF: "null" if self.georef is None else self.georef.to_json(),
            _TAG_UNIT: unit or "",
        }
        try:
            with rasterio.open(
                path,
                "w",
                driver="GTiff",
                width=nx,
                height=ny,
                count=1,
                dtype="float32",
                transform=transform,
                compress="deflate",
                predictor=3,
            ) as dst:
                dst.write(z, 1)
                dst.update_tags(**tags)
        except (RasterioError, OSError) as err:
            raise TerrainError(f"cannot write terrain GeoTIFF {os.fspath(path)!r}: {err}") from err


# ---------------------------------------------------------------------- raster reading


def _read_band(path: str | os.PathLike, window=None) -> dict[str, Any]:
    """Band 1 (float64, scale/offset applied), its invalid mask and the raster metadata.

    ``window``: ``None`` (the whole band), or a callable of the metadata dict giving the file
    pixels to read, ``(row_off, col_off, height, width)``; ``out["window"]`` records them
    (the whole raster's transform and shape stay in ``transform`` and ``shape``)."""
    from rasterio.windows import Window

    name = os.fspath(path)
    with _open_raster(name) as src:
        meta = _raster_meta(src)
        win = None if window is None else window(meta)
        if win is not None:
            r0, c0, h, w = win
            if (r0, c0, h, w) == (0, 0, src.height, src.width):
                win = None
        rw = None if win is None else Window(win[1], win[0], win[3], win[2])
        band = src.read(1, window=rw).astype(np.float64)
        valid = src.read_masks(1, window=rw) != 0
        declared = src.nodata is not None or any(
            f.name != "all_valid" for f in src.mask_flag_enums[0])
        scale, offset = src.scales[0], src.offsets[0]
        out = {**meta, "window": win}
    out["sentinels"] = {}
    if not declared:
        with np.errstate(invalid="ignore"):
            hit = np.isin(band, NODATA_SENTINELS) | (np.abs(band) > _SENTINEL_ABS)
        if hit.any():
            vals, counts = np.unique(band[hit], return_counts=True)
            out["sentinels"] = {float(v): int(c) for v, c in zip(vals, counts)}
            valid = valid & ~hit
    if scale is not None and offset is not None and (scale != 1.0 or offset != 0.0):
        band = band * scale + offset
    t = out["transform"]
    if t.b != 0.0 or t.d != 0.0:
        raise TerrainError(
            f"terrain raster {name!r} has a rotated or sheared transform "
            f"(b={t.b}, d={t.d}); warp it to a north-up grid first (gdalwarp)"
        )
    if t.a == 0.0 or t.e == 0.0:
        raise TerrainError(f"terrain raster {name!r} has a zero pixel size in its transform")
    if out["shape"][0] < 2 or out["shape"][1] < 2:
        raise TerrainError(f"terrain raster {name!r} must be at least 2x2, got {out['shape']}")
    out["band"] = band
    out["invalid"] = ~valid | ~np.isfinite(band)
    out["res"] = (abs(t.e), abs(t.a))
    return out


def _block_max(raw: dict[str, Any], f: int) -> dict[str, Any]:
    """`_read_band`'s band as blocks of f x f pixels from its first row and column (the last
    ones partial), each node (at its block's centre) the highest valid pixel within f + 1/2
    pixels of that centre along each axis (`_reach_max`): so every pixel of the four coarse
    cells round a node is under it, and the coarse grid's bilinear ground is nowhere under
    the raster's own (a block's own maximum alone is not: a peak at a block's edge next to a
    low block stands above the mean of the two). A block of invalid pixels only is invalid.
    ``raw["resample"]`` records f (`_local_grid` places the nodes at the blocks' centres)."""
    band, invalid = raw["band"], raw["invalid"]
    h, w = band.shape
    hc, wc = -(-h // f), -(-w // f)
    b = np.where(invalid, -np.inf, band)
    bm = _reach_max(_reach_max(b, f, 0), f, 1)
    own = np.full((hc * f, wc * f), True)
    own[:h, :w] = invalid
    bad = own.reshape(hc, f, wc, f).all(axis=(1, 3))
    res = raw["res"]
    return {**raw, "band": np.where(bad, 0.0, bm), "invalid": bad, "resample": f,
            "res": (res[0] * f, res[1] * f)}


def _reach_max(a: np.ndarray, f: int, axis: int) -> np.ndarray:
    """Along ``axis``, for each block k of f pixels, the max of ``a`` over the pixels i with
    ``|i - c_k| <= f + 1/2``, ``c_k = k f + (f - 1)/2`` the block's centre (pixels off the
    array count as -inf): the pixels whose centres a coarse cell next to node k spans, and
    the fine nodes bilinear interpolation reads there."""
    lo = math.ceil((f - 1) / 2 - f - 0.5)
    hi = math.floor((f - 1) / 2 + f + 0.5)
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    nb = -(-n // f)
    pad = [(-lo, max(0, (nb - 1) * f + hi - (n - 1)))] + [(0, 0)] * (a.ndim - 1)
    p = np.pad(a, pad, constant_values=-np.inf)
    win = np.lib.stride_tricks.sliding_window_view(p, hi - lo + 1, axis=0)
    return np.moveaxis(win[0:nb * f:f].max(axis=-1), 0, axis)


def _handle_nodata(band, invalid, res, path, nodata: str) -> np.ndarray:
    name = os.fspath(path)
    count = int(np.count_nonzero(invalid))
    if count == 0:
        return band
    if count == band.size:
        raise TerrainError(f"terrain raster {name!r} is all nodata ({count} cells)")
    if nodata == "error":
        raise TerrainError(
            f"terrain raster {name!r} has {count} nodata/NaN cell(s) of {band.size}; "
            "pass nodata='fill' to fill them from the nearest valid cell"
        )
    from scipy.ndimage import distance_transform_edt

    # Indices of the nearest valid (zero in `invalid`) cell, in map distance.
    dist, (rows, cols) = distance_transform_edt(
        invalid, sampling=res, return_distances=True, return_indices=True
    )
    _fill_warning(name, count, band.size, float(dist.max()) / min(res), "the raster")
    return band[rows, cols]


def _fill_warning(name: str, count: int, size: int, far: float, what: str) -> None:
    """The warning on filled nodata cells where one is more than `FILL_WARN_CELLS` cells
    (``far``) from a valid one."""
    if far > FILL_WARN_CELLS:
        warnings.warn(TerrainWarning(
            f"terrain raster {name!r}: {count} nodata cell(s) ({100 * count / size:.3g} % "
            f"of {what}) filled from the nearest valid cell, some {far:.0f} cells from one: "
            "the heights there are guesses (a route over them keeps its clearance from "
            "guessed ground); fill the holes from another DEM, or keep the mission off them"),
            stacklevel=4)


#: Pixels read beyond a window's edge to fill its nodata from (`_fill_window`), at first.
FILL_MARGIN = 32


def _fill_window(path, raw: dict[str, Any]) -> np.ndarray:
    """A window's nodata cells filled from the nearest valid cell of the whole raster, as a
    whole read fills them (`_handle_nodata`), without reading it whole: the window is read
    again with a margin of `FILL_MARGIN` pixels (4 x more each time) until every nodata
    cell's nearest valid cell in that read is nearer than anything outside it (the read's
    cut sides, those not at the raster's edge), or the read is the whole raster. Equal
    distances may pick another cell of the same distance than the whole read."""
    from scipy.ndimage import distance_transform_edt

    name = os.fspath(path)
    H, W = raw["shape"]
    r0, c0, h, w = raw["window"]
    ry, rx = raw["res"]
    m = FILL_MARGIN
    while True:
        R0, C0 = max(r0 - m, 0), max(c0 - m, 0)
        R1, C1 = min(r0 + h + m, H), min(c0 + w + m, W)
        big = _read_band(path, lambda meta, b=(R0, C0, R1 - R0, C1 - C0): b)
        inv = big["invalid"]
        if inv.all():
            if (R0, C0, R1, C1) == (0, 0, H, W):
                raise TerrainError(f"terrain raster {name!r} is all nodata ({inv.size} cells)")
            m *= 4
            continue
        dist, (rows, cols) = distance_transform_edt(inv, sampling=raw["res"],
                                                    return_distances=True, return_indices=True)
        sl = (slice(r0 - R0, r0 - R0 + h), slice(c0 - C0, c0 - C0 + w))
        rr, cc = np.mgrid[sl]
        # The distance from each cell to the nearest pixel outside the read (its cut sides).
        out = np.full((h, w), np.inf)
        if R0 > 0:
            out = np.minimum(out, (rr + 1) * ry)
        if R1 < H:
            out = np.minimum(out, (R1 - R0 - rr) * ry)
        if C0 > 0:
            out = np.minimum(out, (cc + 1) * rx)
        if C1 < W:
            out = np.minimum(out, (C1 - C0 - cc) * rx)
        inner = raw["invalid"]
        if np.all(dist[sl][inner] < out[inner]):
            break
        m *= 4
    _fill_warning(name, int(inner.sum()), inner.size, float(dist[sl][inner].max()) / min(ry, rx),
                  "the window read")
    return big["band"][rows[sl], cols[sl]]


def _frame(raw: dict[str, Any], unit: str | None, path) -> dict[str, Any]:
    """The whole raster's local frame from its metadata alone (transform, CRS, shape, band
    unit): the south-west pixel centre ``x_min, y_min`` and pixel size ``d_x, d_y`` in the CRS,
    the flips to south-to-north rows, and, for an ordinary raster, the scales ``kx, ky`` to
    local units, ``z_scale`` and the `GeoRef` (``None`` for a file of `Terrain.to_geotiff`,
    whose frame its tags say)."""
    t, crs, tags = raw["transform"], raw["crs"], raw["tags"]
    H, W = raw["shape"]
    # Pixel centres: X_j = c + (j + 1/2) a, Y_r = f + (r + 1/2) e.
    if t.e < 0:
        y_min, d_y = t.f + (H - 0.5) * t.e, -t.e
    else:
        y_min, d_y = t.f + 0.5 * t.e, t.e
    if t.a < 0:
        x_min, d_x = t.c + (W - 0.5) * t.a, -t.a
    else:
        x_min, d_x = t.c + 0.5 * t.a, t.a
    out = {"x_min": x_min, "y_min": y_min, "d_x": d_x, "d_y": d_y, "flip_rows": t.e < 0,
           "flip_cols": t.a < 0, "shape": (H, W), "fdsjax": bool(tags.get(_TAG_FORMAT))}
    if out["fdsjax"]:
        return out

    unit_m = _unit_m(unit or "km")
    z_scale = _HEIGHT_UNIT_M.get(raw["height_unit"], 1.0) / unit_m
    if crs is None:
        k, wkt, geographic = 1.0 / unit_m, "", False
        kx = ky = k
    elif crs.is_geographic:
        lat_lo, lat_hi = y_min, y_min + (H - 1) * d_y
        if not (-90.0 <= lat_lo and lat_hi <= 90.0):
            raise TerrainError(
                f"terrain raster {os.fspath(path)!r}: latitudes {lat_lo}..{lat_hi} "
                "are outside [-90, 90]"
            )
        lat0 = math.radians(0.5 * (lat_lo + lat_hi))
        ky = EARTH_RADIUS_M * math.pi / 180.0 / unit_m
        kx = math.cos(lat0) * ky
        wkt, geographic = crs.to_wkt(), True
    elif crs.is_projected:
        _, factor = crs.linear_units_factor
        kx = ky = factor / unit_m
        # Ground units where the CRS is off true scale at the centre (Web Mercator).
        span_x, span_y = (W - 1) * d_x, (H - 1) * d_y
        scale = ground_scale(_crs_to_lonlat(crs), (x_min + 0.5 * span_x, y_min + 0.5 * span_y),
                             0.01 * max(span_x, span_y), factor)
        if scale is not None and np.any(np.abs(scale - 1.0) > TRUE_SCALE_TOL):
            kx, ky = kx * float(scale[0]), ky * float(scale[1])
        wkt, geographic = crs.to_wkt(), False
    else:
        raise TerrainError(
            f"terrain raster {os.fspath(path)!r}: CRS {crs} is neither projected nor "
            "geographic; reproject it first"
        )
    out.update(kx=kx, ky=ky, z_scale=z_scale,
               georef=GeoRef(wkt, (1.0 / kx, 0.0, x_min, 0.0, 1.0 / ky, y_min), geographic))
    return out


def _local_grid(raw: dict[str, Any], band: np.ndarray, unit: str | None, path) -> dict[str, Any]:
    """Map the north-up (or south-up) raster (or its window) to the south-to-north local grid.

    A window keeps the whole raster's frame: its first node is at ``(j0*dx, i0*dy)``, ``i0,
    j0`` its south-west pixel's row and column in the whole raster's south-to-north grid."""
    fr = _frame(raw, unit, path)
    H, W = fr["shape"]
    r0, c0, h, w = raw.get("window") or (0, 0, H, W)
    f = raw.get("resample", 1)
    hc, wc = band.shape  # (h, w), or the blocks of f x f pixels (`_block_max`)
    if fr["flip_rows"]:
        band = band[::-1]
    if fr["flip_cols"]:
        band = band[:, ::-1]
    # The first node's row and column in the whole raster's south-to-north pixel grid (a
    # block's centre: a half-integer where f is even).
    i0 = H - 1 - r0 - (hc - 1) * f - 0.5 * (f - 1) if fr["flip_rows"] else r0 + 0.5 * (f - 1)
    j0 = W - 1 - c0 - (wc - 1) * f - 0.5 * (f - 1) if fr["flip_cols"] else c0 + 0.5 * (f - 1)

    if fr["fdsjax"]:
        if (i0, j0) != (0, 0) or (hc, wc) != (H, W):
            raise TerrainError(f"terrain raster {os.fspath(path)!r}: a file written by fdsjax "
                               "is read whole, not by a window")
        return _fdsjax_grid(raw["tags"], band, fr["x_min"], fr["y_min"], fr["d_x"], fr["d_y"],
                            unit, path)
    dx, dy = fr["d_x"] * fr["kx"], fr["d_y"] * fr["ky"]
    return {
        "z": band * fr["z_scale"],
        "x0": j0 * dx,
        "y0": i0 * dy,
        "dx": f * dx,
        "dy": f * dy,
        "georef": fr["georef"],
    }


@contextlib.contextmanager
def _open_raster(name: str):
    """``rasterio.open(name)`` with at least one band, rasterio's and the OS's errors (also
    those raised while the caller reads it) as `TerrainError` naming the file. A raster
    without a geotransform is legal input: its pixel grid is used as is (no warning)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(name) as src:
                if src.count < 1:
                    raise TerrainError(f"terrain raster {name!r} has no bands")
                yield src
    except TerrainError:
        raise
    except (RasterioError, OSError) as err:
        raise TerrainError(f"cannot read terrain raster {name!r}: {err}") from err


def _raster_meta(src) -> dict[str, Any]:
    """An open rasterio dataset's frame, as `_frame` reads it: ``transform``, ``crs``,
    ``tags``, ``height_unit`` (the first band's declared unit, lower case) and ``shape``."""
    return {"transform": src.transform, "crs": src.crs, "tags": src.tags(),
            "height_unit": (src.units[0] or "").strip().lower(),
            "shape": (src.height, src.width)}


def raster_frame(path: str | os.PathLike, *, unit: str | None = None) -> dict[str, Any]:
    """The local frame of an ordinary raster from its metadata alone (no pixel is read):
    ``georef`` (`GeoRef`), ``extent`` ``(xmin, xmax, ymin, ymax)`` of its pixel centres and
    ``dx, dy`` in ``unit`` (default km), ``shape`` ``(ny, nx)``; ``None`` for a file written
    by `Terrain.to_geotiff` (read whole, its frame is in its tags).

    Raises:
        TerrainError: unreadable file, or a frame `Terrain.from_raster` would refuse.
    """
    name = os.fspath(path)
    with _open_raster(name) as src:
        box = _raster_meta(src)
    t = box["transform"]
    if t.b != 0.0 or t.d != 0.0 or t.a == 0.0 or t.e == 0.0 or min(box["shape"]) < 2:
        return None  # from_raster's own error says what is wrong
    fr = _frame(box, unit, path)
    if fr["fdsjax"]:
        return None
    H, W = fr["shape"]
    dx, dy = fr["d_x"] * fr["kx"], fr["d_y"] * fr["ky"]
    return {"georef": fr["georef"], "extent": (0.0, (W - 1) * dx, 0.0, (H - 1) * dy),
            "dx": dx, "dy": dy, "shape": (H, W)}


def _pixel_window(raw: dict[str, Any], box, unit: str | None, path, pad: int = 1,
                  block: int = 1):
    """File pixels ``(row_off, col_off, height, width)`` whose centres cover the local box
    ``(xmin, xmax, ymin, ymax)`` with ``pad`` pixels beyond each side, inside the raster;
    with ``block``, the height and width made whole blocks of so many pixels where the raster
    has them (`_block_max` then takes whole blocks but at the raster's own edge)."""
    t = raw["transform"]
    if t.b != 0.0 or t.d != 0.0 or t.a == 0.0 or t.e == 0.0 or min(raw["shape"]) < 2:
        return None  # read whole: _read_band's own error says what is wrong
    fr = _frame(raw, unit, path)
    H, W = fr["shape"]
    if fr["fdsjax"]:
        return None
    dx, dy = fr["d_x"] * fr["kx"], fr["d_y"] * fr["ky"]
    xmin, xmax, ymin, ymax = box
    j_lo = max(0, int(math.floor(xmin / dx)) - pad)
    j_hi = min(W - 1, int(math.ceil(xmax / dx)) + pad)
    i_lo = max(0, int(math.floor(ymin / dy)) - pad)
    i_hi = min(H - 1, int(math.ceil(ymax / dy)) + pad)
    if j_hi - j_lo < 1 or i_hi - i_lo < 1:  # a box off the raster: the nearest edge pixels
        j_lo, j_hi = min(max(j_lo, 0), W - 2), max(min(j_hi, W - 1), 1)
        i_lo, i_hi = min(max(i_lo, 0), H - 2), max(min(i_hi, H - 1), 1)
        j_hi, i_hi = max(j_hi, j_lo + 1), max(i_hi, i_lo + 1)
    h, w = i_hi - i_lo + 1, j_hi - j_lo + 1
    r0 = H - 1 - i_hi if fr["flip_rows"] else i_lo
    c0 = W - 1 - j_hi if fr["flip_cols"] else j_lo
    h = min(-(-h // block) * block, H - r0)
    w = min(-(-w // block) * block, W - c0)
    return (r0, c0, h, w)


def _fdsjax_grid(tags, band, x_min, y_min, d_x, d_y, unit, path) -> dict[str, Any]:
    """A file written by Terrain.to_geotiff: transform in local units, heights as written."""
    name = os.fspath(path)
    try:
        georef = GeoRef.from_json(tags.get(_TAG_GEOREF, "null"))
        grid = json.loads(tags[_TAG_GRID]) if _TAG_GRID in tags else None
    except (ValueError, KeyError, TypeError) as err:
        raise TerrainError(f"terrain raster {name!r} has corrupt fdsjax tags: {err}") from err
    x0, y0, dx, dy = x_min, y_min, d_x, d_y
    if grid is not None:
        exact = tuple(float(grid[k]) for k in ("x0", "y0", "dx", "dy"))
        # The tags carry the float32 values bit-exactly; trust them only while they still
        # describe this file's transform (a GIS tool may have cropped it and kept the tags).
        if np.allclose(exact, (x0, y0, dx, dy), rtol=1e-6, atol=1e-6 * max(d_x, d_y)):
            x0, y0, dx, dy = exact
    file_unit = tags.get(_TAG_UNIT, "") or None
    if unit is not None and file_unit in _UNIT_M and unit != file_unit:
        s = _UNIT_M[file_unit] / _UNIT_M[unit]
        band = band * s
        x0, y0, dx, dy = x0 * s, y0 * s, dx * s, dy * s
        if georef is not None:
            georef = georef.then_local(s, 0.0, s, 0.0)
    return {"z": band, "x0": x0, "y0": y0, "dx": dx, "dy": dy, "georef": georef}
