"""Force-tunnel spring-damper (thesis section 7.4, eqs 7.26-7.29), discretised for the QP.

All quantities are per world axis (forward ``x``, lateral ``y``), in the world
frame in which ``x*, y*`` were latched.  With the next commanded world velocity
``v+``, ``a = (v+ - v)/dt`` and ``p+ = p + v+ dt``:

* support force (eq 7.28-7.29): ``F_sup(v+) = b v+ + K (p+ - p*)``;
* tunnel law (eq 7.26-7.27): ``M0 a + b0 v+ = F - F_sup(v+)``, which is linear in
  ``v+``: ``c v+ = F + (M0/dt) v - K (p - p*)`` with ``c = M0/dt + b0 + b + K dt``.

The QP keeps the tunnel law as a soft row (``c v+ - s = rhs``) and bounds
``F_sup`` by the slip polygon.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def tunnel_gain(mass_kg: float, damping0_ns_m: float, b_ns_m: float, k_n_m: float, dt_s: float) -> float:
    """``c = M0/dt + b0 + b + K dt`` [N s/m]: the tunnel law's coefficient on ``v+`` (eq 7.26)."""
    return mass_kg / dt_s + damping0_ns_m + b_ns_m + k_n_m * dt_s


def tunnel_rhs(
    force_n: Array, velocity_mps: Array, position_m: Array, anchor_m: Array, mass_kg: float, k_n_m: float, dt_s: float
) -> Array:
    """Right-hand side ``F + (M0/dt) v - K (p - p*)`` [N] of the discretised eq 7.26-7.27."""
    return force_n + (mass_kg / dt_s) * velocity_mps - k_n_m * (position_m - anchor_m)


def support_force_gain(b_ns_m: float, k_n_m: float, dt_s: float) -> float:
    """``b + K dt`` [N s/m]: the support force's coefficient on ``v+`` (eq 7.28-7.29)."""
    return b_ns_m + k_n_m * dt_s


def support_force(velocity_next_mps: Array, position_m: Array, anchor_m: Array, b_ns_m: float, k_n_m: float, dt_s: float) -> Array:
    """``F_sup = b v+ + K (p + v+ dt - p*)`` [N] (eqs 7.28-7.29 at the next sample)."""
    return support_force_gain(b_ns_m, k_n_m, dt_s) * velocity_next_mps + k_n_m * (position_m - anchor_m)


def closed_form_velocity(
    force_n: Array,
    velocity_mps: Array,
    position_m: Array,
    anchor_m: Array,
    mass_kg: float,
    damping0_ns_m: float,
    b_ns_m: float,
    k_n_m: float,
    dt_s: float,
) -> Array:
    """Next world velocity [m/s] that satisfies the tunnel law exactly (no limit binding)."""
    c = tunnel_gain(mass_kg, damping0_ns_m, b_ns_m, k_n_m, dt_s)
    return tunnel_rhs(force_n, velocity_mps, position_m, anchor_m, mass_kg, k_n_m, dt_s) / c


def polygon_normals(sides: int) -> Array:
    """Outward unit normals (sides, 2) of the regular N-gon inscribed in a circle."""
    ang = 2.0 * np.pi * np.arange(sides) / sides
    return np.stack([np.cos(ang), np.sin(ang)], axis=1)


def polygon_apothem(radius: float, sides: int) -> float:
    """Distance from the centre to each face of the inscribed N-gon: ``r cos(pi/N)``."""
    return radius * float(np.cos(np.pi / sides))


def drag_anchor(position_m: Array, anchor_m: Array, stiffness_n_m: Array, max_force_n: float) -> Array:
    """Anchor ``p*`` moved towards ``p`` so that the spring force ``|K (p - p*)| <= max_force_n``.

    With ``max_force = frac * apothem`` the spring force alone stays inside the
    slip polygon, so ``u = 0`` always satisfies every hard row and the QP is
    feasible by construction.  Physically the anchor slides, as a friction-limited
    spring would, instead of asking the wheels for a force that makes them slip.
    """
    d = np.asarray(position_m, dtype=float) - np.asarray(anchor_m, dtype=float)
    spring = np.asarray(stiffness_n_m, dtype=float) * d
    n = float(np.hypot(spring[0], spring[1]))
    if n <= max_force_n:
        return np.asarray(anchor_m, dtype=float)
    return np.asarray(position_m, dtype=float) - d * (max_force_n / n)
