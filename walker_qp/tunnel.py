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

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
#: A per-axis value: one axis as a float, or all axes as an array (the formulas broadcast).
Axes = float | Array


def tunnel_gain(mass_kg: float, damping0_ns_m: float, b_ns_m: Axes, k_n_m: Axes, dt_s: float) -> Axes:
    """``c = M0/dt + b0 + b + K dt`` [N s/m]: the tunnel law's coefficient on ``v+`` (eq 7.26)."""
    return mass_kg / dt_s + damping0_ns_m + b_ns_m + k_n_m * dt_s


def tunnel_rhs(
    force_n: Axes, velocity_mps: Axes, position_m: Axes, anchor_m: Axes, mass_kg: float, k_n_m: Axes, dt_s: float
) -> Axes:
    """Right-hand side ``F + (M0/dt) v - K (p - p*)`` [N] of the discretised eq 7.26-7.27."""
    return force_n + (mass_kg / dt_s) * velocity_mps - k_n_m * (position_m - anchor_m)


def support_force_gain(b_ns_m: Axes, k_n_m: Axes, dt_s: float) -> Axes:
    """``b + K dt`` [N s/m]: the support force's coefficient on ``v+`` (eq 7.28-7.29)."""
    return b_ns_m + k_n_m * dt_s


def support_force(
    velocity_next_mps: Axes,
    position_m: Axes,
    anchor_m: Axes,
    b_ns_m: Axes,
    k_n_m: Axes,
    dt_s: float,
) -> Axes:
    """``F_sup = b v+ + K (p + v+ dt - p*)`` [N] (eqs 7.28-7.29 at the next sample)."""
    return support_force_gain(b_ns_m, k_n_m, dt_s) * velocity_next_mps + k_n_m * (position_m - anchor_m)


def closed_form_velocity(
    force_n: Axes,
    velocity_mps: Axes,
    position_m: Axes,
    anchor_m: Axes,
    mass_kg: float,
    damping0_ns_m: float,
    b_ns_m: Axes,
    k_n_m: Axes,
    dt_s: float,
) -> Axes:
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


def critical_damping(
    mass_kg: float, damping0_ns_m: float, k_n_m: float, k_interaction_n_m: float, b_interaction_ns_m: float
) -> float:
    """Tunnel damping ``b`` [N s/m] that makes the held walker critically damped (ch. 5).

    With the tunnel on, the walker obeys eq 7.26 ``M0 x'' + b0 x' = F - b x' - K (x - x*)``
    and the user's hand force is the interaction spring-damper of section 5.2,
    ``F = K_i (x_t - x) + b_i (x_t' - x')``.  For a torso held still (caught) the
    walker is the second-order system ``M0 s^2 + (b0 + b + b_i) s + (K + K_i)``;
    critical damping, the fastest return to rest without overshoot, is
    ``b0 + b + b_i = 2 sqrt(M0 (K + K_i))``.  The platform's own response (eq 5.6,
    ``omega_n = 10.6 rad/s``) is three times faster than this pair's
    ``sqrt((K + K_i)/M0) = 3.5 rad/s``, so it does not move it (the fourth-order
    check is in ``tests/test_fall_prevention.py``).
    """
    return max(0.0, 2.0 * (mass_kg * (k_n_m + k_interaction_n_m)) ** 0.5 - damping0_ns_m - b_interaction_ns_m)


def rest_damping(slip_force_n: float, rest_speed_mps: float, damping0_ns_m: float, zeta: float) -> float:
    """Tunnel damping ``b`` [N s/m] of the hold: no push the wheels can hold moves the walker faster
    than the rest speed.

    Held, the walker obeys eq 7.26, ``M0 x'' + (b0 + b) x' = F - K (x - x*)``, and the support
    force of eqs 7.28-7.29 is kept within the slip bound ``F_max`` (section 7.2.1.1; the QP's hard
    polygon rows), so the net force on the walker, the user's push less the spring, is at most
    ``F_max`` while the wheels hold.  Against the admittance alone (the torso may move with the
    walker, so the interaction damping ``b_i`` of section 5.2 is not counted on) a force step ``F``
    gives the first-order command ``M0 s + b0 + b``: it rises monotonically to ``F / (b0 + b)`` with
    the time constant ``M0 / (b0 + b)`` (14 ms), a step to the platform, whose velocity loop (eqs
    5.5-5.6) overshoots a step by ``M_p = exp(-zeta pi / sqrt(1 - zeta^2))`` = 0.58.  So
    ``b = (1 + M_p) F_max / v_rest - b0`` = 1.58 x 80 / 0.03 - 60 = 4158 N s/m keeps every held walker
    below the rest speed (:func:`critical_damping`'s 349 N s/m let a 24 N relaxation of the push
    within 0.7 s move it at 0.039 m/s, the rebound of issue 11, and an 80 N push at 0.22 m/s).  The
    spring then returns the walker over the slow mode ``(K + K_i) / (b0 + b + b_i)`` = 0.18 1/s,
    below the rest speed; the fourth-order loop with the platform (eq 5.6) is checked in
    ``tests/test_support_law.py``.
    """
    overshoot = math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta * zeta))
    return max(0.0, (1.0 + overshoot) * slip_force_n / rest_speed_mps - damping0_ns_m)


def zv_shaper(zeta: float, wn_rad_s: float) -> tuple[float, float, float]:
    """Zero-vibration input shaper of the platform (eq 5.3): ``(A1, A2, T)``.

    A command step split into ``A1`` now and ``A2`` after half a damped period
    ``T = pi / (omega_n sqrt(1 - zeta^2))`` leaves the second-order velocity
    response with no residual oscillation (Singer and Seering 1990): with the
    thesis's ``zeta = 0.17`` an unshaped step overshoots by 57 % (eq 5.5), which
    is the platform reversing after a sudden stop.
    ``A1 = 1/(1+k)``, ``A2 = k/(1+k)``, ``k = exp(-zeta pi / sqrt(1 - zeta^2))``.
    """
    root = (1.0 - zeta * zeta) ** 0.5
    k = float(np.exp(-zeta * np.pi / root))
    return 1.0 / (1.0 + k), k / (1.0 + k), float(np.pi / (wn_rad_s * root))


def shaped_stop_distance(zeta: float, wn_rad_s: float) -> float:
    """Distance per unit speed [s] the platform travels in a ZV-shaped stop (eq 5.3).

    The velocity error of the second-order response to a step integrates to
    ``2 zeta / omega_n`` per unit step; the shaper holds ``A2`` of the speed for
    ``T`` more: ``d / v0 = 2 zeta / omega_n + A2 T``.
    """
    _a1, a2, t = zv_shaper(zeta, wn_rad_s)
    return 2.0 * zeta / wn_rad_s + a2 * t


def stop_profile(t_since_s: float, v0: Array, zeta: float, wn_rad_s: float, coast_s: float = 0.0) -> Array | None:
    """The ZV-shaped stop command [m/s] ``t_since_s`` after the trigger, or None once it is over.

    ``v0`` for ``coast_s`` (the walker goes on to stop under the torso, :func:`coast_time`), then
    ``A2 v0`` for half a damped period, then 0 (the step ``v0 -> 0`` shaped by :func:`zv_shaper`).
    """
    _a1, a2, t = zv_shaper(zeta, wn_rad_s)
    if t_since_s < coast_s - 1e-9:
        return np.array(v0, dtype=float)
    if t_since_s < coast_s + t - 1e-9:
        return a2 * np.asarray(v0, dtype=float)
    return None


def stop_displacement(t_since_s: float, v0: Array, zeta: float, wn_rad_s: float, coast_s: float = 0.0) -> Array:
    """Where the platform is expected [m, from its position at the trigger] ``t_since_s`` into the
    planned stop (:func:`stop_profile`): the command's integral plus the platform's velocity lag
    (eq 5.3, ``2 zeta / omega_n`` per unit of speed still to shed).  At the end it is
    ``v0 (coast_s + shaped_stop_distance)``, the anchor of the hold.
    """
    v = np.asarray(v0, dtype=float)
    _a1, a2, t = zv_shaper(zeta, wn_rad_s)
    tc = min(max(t_since_s, 0.0), coast_s)
    ts = min(max(t_since_s - coast_s, 0.0), t)
    cmd = stop_profile(t_since_s, v, zeta, wn_rad_s, coast_s)
    left = v if cmd is None else v - cmd
    return v * (tc + a2 * ts) + (2.0 * zeta / wn_rad_s) * left


def coast_time(v0: Array, torso_offset_m: Array, zeta: float, wn_rad_s: float, max_coast_s: float) -> float:
    """How long [s] the walker keeps its speed after a trigger so that its shaped stop ends under
    the torso: ``(d·v0/|v0| - |v0| d_stop) / |v0|``, clipped to ``[0, max_coast_s]``.

    ``torso_offset_m`` is the torso's position relative to the walker, ``F / K_i`` by the
    interaction model of section 5.2 (a user pushing a walker at speed ``v`` through the
    admittance leads it by ``b0 v / K_i``: 0.32 m at 0.8 m/s); ``d_stop`` is
    :func:`shaped_stop_distance`.  The body-weight-support harness hangs from the walker
    (section 3.2) and restores a falling torso towards the point under its attachment: a walker
    stopped where the trigger found it leaves a forward or backward fall's rope pulling the
    wrong way (docs/fall-prevention.md, "Support law").
    """
    v = np.asarray(v0, dtype=float)[:2]
    speed = float(np.hypot(v[0], v[1]))
    if speed < 1e-6:
        return 0.0
    ahead = float(np.dot(np.asarray(torso_offset_m, dtype=float)[:2], v)) / speed
    return float(min(max((ahead - speed * shaped_stop_distance(zeta, wn_rad_s)) / speed, 0.0), max_coast_s))
