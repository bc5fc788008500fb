"""Longitudinal dynamics: wheel demand from a speed trace (paper eqs. 2-3)."""

from __future__ import annotations

import numpy as np

from ..vehicle import Body


def wheel_demand(body: Body, speed_mps, grade_rad, dt_s: float):
    """Wheel speed and wheel torque demanded on each step of a speed trace.

    Step k runs from sample k to k+1. The acceleration is the forward difference
    ``a_k = (v_{k+1} - v_k) / dt`` and the speed is the step mean ``(v_k + v_{k+1}) / 2``, so the
    inertial term integrates exactly to the change of kinetic energy. Rolling resistance acts only
    while the vehicle moves; at standstill the brake holds the car (demand 0).

    Parameters
    ----------
    body : Body
    speed_mps : array (n,)
        Speed samples [m/s].
    grade_rad : array (n,)
        Road grade samples [rad]; the step uses their mean.
    dt_s : float
        Sample period [s].

    Returns
    -------
    mean_speed_mps, accel_mps2, wheel_speed_rad_per_s, demand_torque_nm, demand_force_n : arrays (n-1,)
    """
    v = np.asarray(speed_mps, float)
    g = np.asarray(grade_rad, float)
    vm = 0.5 * (v[1:] + v[:-1])
    a = np.diff(v) / dt_s
    th = 0.5 * (g[1:] + g[:-1])
    moving = vm > 0
    m = body.mass_kg
    f_inertia = body.rotating_mass_factor * m * a
    f_roll = np.where(moving, m * body.gravity_m_per_s2 * body.rolling_coefficient * np.cos(th), 0.0)
    f_grade = np.where(moving, m * body.gravity_m_per_s2 * np.sin(th), 0.0)
    f_aero = 0.5 * body.air_density_kg_per_m3 * body.drag_coefficient * body.frontal_area_m2 * vm**2
    force = f_inertia + f_roll + f_grade + f_aero
    return vm, a, vm / body.tyre_radius_m, force * body.tyre_radius_m, force
