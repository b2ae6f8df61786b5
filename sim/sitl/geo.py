"""Flat-earth conversion between the swarm's local NED frame and WGS-84 lat/lon.

Equirectangular approximation about the home point (error < 1 cm per km for
the few-hundred-metre areas a simulated swarm flies in).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["EARTH_RADIUS_M", "ned_to_geodetic", "geodetic_to_ned"]

EARTH_RADIUS_M = 6378137.0
"""WGS-84 equatorial radius."""


def ned_to_geodetic(ned_m: Tensor, home_lat_deg: float, home_lon_deg: float, home_alt_m: float) -> tuple[Tensor, Tensor, Tensor]:
    """``ned_m`` ``(..., 3)`` metres from home -> ``(lat_deg, lon_deg, alt_amsl_m)``, each ``(...)``."""
    lat0 = math.radians(home_lat_deg)
    lat = home_lat_deg + torch.rad2deg(ned_m[..., 0] / EARTH_RADIUS_M)
    lon = home_lon_deg + torch.rad2deg(ned_m[..., 1] / (EARTH_RADIUS_M * math.cos(lat0)))
    alt = home_alt_m - ned_m[..., 2]
    return lat, lon, alt


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_amsl_m: float, home_lat_deg: float, home_lon_deg: float, home_alt_m: float) -> tuple[float, float, float]:
    """One point's ``(north_m, east_m, down_m)`` from home."""
    lat0 = math.radians(home_lat_deg)
    north = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - home_lon_deg) * EARTH_RADIUS_M * math.cos(lat0)
    return north, east, home_alt_m - alt_amsl_m
