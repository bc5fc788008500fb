"""Unit conversion constants. SI is used everywhere inside the package; these are for the edges."""

import math

KMH_PER_MPS = 3.6
"""km/h in one m/s."""
RAD_PER_S_PER_RPM = 2.0 * math.pi / 60.0
"""rad/s in one rpm."""
J_PER_KWH = 3.6e6
"""J in one kWh."""
G_PER_KG = 1000.0
"""g in one kg."""
S_PER_H = 3600.0
"""s in one h."""
STANDARD_GRAVITY_M_PER_S2 = 9.81
"""Gravitational acceleration used by the road-load model [m/s^2]."""


def rpm_to_rad_per_s(rpm):
    """Convert a rotational speed from rpm to rad/s."""
    return rpm * RAD_PER_S_PER_RPM


def rad_per_s_to_rpm(rad_per_s):
    """Convert a rotational speed from rad/s to rpm."""
    return rad_per_s / RAD_PER_S_PER_RPM
