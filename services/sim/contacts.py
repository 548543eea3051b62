"""Contacts of the held swab (throat, tube, break-off), of the cup with the patient's mouth, and a swab's release
(World.step)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from services.interfaces.sim import HeadPiece, SwabStatus
from services.station import geometry as g
from services.station.geometry import FloatArray

# A released swab whose head is at least this deep in a tube stays in it.
STAYS_IN_TUBE_MM = 20.0

if TYPE_CHECKING:
    from .world import Contacts, Swab, World


def angle(u: FloatArray, v: FloatArray) -> float:
    """g.angle_between(u, v) for float64 3-vectors, the same floats: np.cross's products and differences
    written out (np.cross's call cost more than the rest), the norm and the dot product still numpy's."""
    u0, u1, u2 = u.tolist()
    v0, v1, v2 = v.tolist()
    n = np.array([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0])
    return float(math.atan2(float(np.linalg.norm(n)), float(u @ v)))


def swab_contacts(w: World, s: Swab, tip: FloatArray, dt: float, c: Contacts, ev: list[str]) -> None:
    """Throat contact, tube insertion, tube bottom and break-off for the held, unbroken swab (`tip`: s.tip())."""
    z = s.pose[:3, 2]
    p = w.st.cfg.patient
    P0, n = w.target
    d = tip - P0
    pen = -float(d @ n)
    lateral = float(np.linalg.norm(d + pen * n))
    on_wall = lateral <= p.surface_radius_mm and pen < 50.0
    if w.wall is not None:
        # The compliant wall (docs/sim.md): it follows the tip everywhere, so the rate at first touch is real.
        wc = w.wall.contact(tip, z, P0, n, dt)
        if not on_wall:  # beside the wall's surface (or through it): no contact, the rates still followed
            wc = replace(wc, normal_n=0.0, friction_n=np.zeros(3), axial_n=0.0)
        w.wall_contact, fn = wc, wc.normal_n
        if fn > 0.0:
            c.force["throat"] = wc.axial_n
    elif pen > 0 and on_wall:
        fn = p.stiffness_n_per_mm * pen
        c.force["throat"] = fn * max(0.0, -float(n @ z))
    else:
        fn = 0.0
    if pen > 0 and on_wall and lateral <= p.target_radius_mm and fn >= p.sample_force_n:
        s.contact_s += dt
        if not s.sampled and s.contact_s >= p.sample_time_s:
            s.sampled = True
            ev.append(f"{s.id} sampled")
    rk = w.st.cfg.rack
    up = w.st.rack[:3, 2]
    s.tube, s.insertion, s.bend_deg = None, 0.0, 0.0
    zu = float(z @ up)
    # A swab not pointing down enters no tube; one pointing down only a tube whose rim is above its tip: the
    # 16 depths at once pick those (a margin far above rounding), each then computed as before, in order.
    near = np.flatnonzero((w.rims - tip) @ up > -1e-6) if zu < -1e-6 else ()
    for i in near:
        name, rim = w.rim_items[i]
        depth = float((rim - tip) @ up)
        if depth <= 0:
            continue
        sc = float((rim - s.pose[:3, 3]) @ up) / zu  # distance along the swab to the rim plane
        cross = s.pose[:3, 3] + sc * z
        if not (0.0 <= sc <= s.length) or np.linalg.norm(cross - rim) > rk.inner_radius_mm + 0.5:
            continue
        s.tube, s.insertion = name, s.length - sc
        s.bend_deg = math.degrees(angle(z, -up))
        free = w.tube_free_depth(name, s)  # a used tube is blocked by what is already in it
        if depth > free:
            c.force["tube_bottom"] = rk.bottom_stiffness_n_per_mm * (depth - free) * -zu
        if s.bend_deg > rk.bend_free_deg:
            c.force["bend"] = rk.bend_stiffness_n_per_deg * (s.bend_deg - rk.bend_free_deg)
        if s.insertion >= w.st.cfg.swab.breakpoint_mm and s.bend_deg >= rk.break_angle_deg:
            ev.append(break_off(w, s, name))
        return
    local = g.apply(w._to_rack, tip)
    half = w.rack_half
    if abs(local[0]) <= half[0] and abs(local[1]) <= half[1] and local[2] < rk.rim_height_mm:
        c.collisions.add("tube_rack")

def break_off(w: World, s: Swab, tube: str) -> str:
    bp = w.st.cfg.swab.breakpoint_mm
    rim, up = w.st.tube_rims[tube], w.st.rack[:3, 2]
    # The head piece drops to the tube bottom; the handle part stays on the cup.
    free = w.tube_free_depth(tube, s)
    pose = g.transform(g.frame_from_normal_up(-up, w.st.rack[:3, 1]), rim - up * (free - bp))
    s.head = HeadPiece(tube=tube, pose_world=g.flat(pose), length_mm=bp)
    s.length -= bp
    s.broken, s.insertion = True, 0.0
    return f"{s.id} broke at the rim of {tube} ({s.bend_deg:.1f} deg)"

def mouth(w: World, cup: FloatArray, held: Swab | None, tip: FloatArray | None, c: Contacts) -> None:
    """Collisions with the bite block, the oral cavity and the face (ground truth for evaluation); `tip`: the
    held swab's tip (held.tip())."""
    p = w.st.cfg.patient
    to_local = w._to_patient
    cl = g.apply(to_local, cup[:3, 3])
    if cl[0] > -1.0 and abs(cl[1]) < p.flange_mm[0] and abs(cl[2]) < p.flange_mm[1]:
        c.collisions.add("robot_face")
    if held is None or tip is None:
        return
    h, t = g.apply(to_local, held.pose[:3, 3]), g.apply(to_local, tip)
    r = w.st.cfg.swab.head_diameter_mm / 2
    if h[0] < 0.0 < t[0]:
        f = -h[0] / (t[0] - h[0])
        y, zz = h[1:] + f * (t[1:] - h[1:])
        inside = abs(y) <= p.opening_mm[0] / 2 - r and abs(zz) <= p.opening_mm[1] / 2 - r
        near = abs(y) < 3 * p.flange_mm[0] and abs(zz) < 3 * p.flange_mm[1]
        if near and not inside:
            c.collisions.add("bite_block")
    if p.lips_mm < t[0] < p.lips_mm + p.target_depth_mm and (
        abs(t[1]) > p.cavity_mm[0] / 2 - r or abs(t[2]) > p.cavity_mm[1] / 2 - r
    ):
        c.collisions.add("oral_cavity")


def release(w: World, s: Swab) -> str:
    """The held swab let go: into its tube (deep enough), back into its sleeve, or dropped (World.step)."""
    s.grip = None
    if s.broken:
        s.status = SwabStatus.DROPPED
        return f"released broken {s.id}"
    if s.tube is not None and s.insertion >= STAYS_IN_TUBE_MM:
        # It slides down until the head rests on the tube bottom, the handle sticking out.
        rim, up = w.st.tube_rims[s.tube], w.st.rack[:3, 2]
        R = g.frame_from_normal_up(-up, w.st.rack[:3, 1])
        free = w.tube_free_depth(s.tube, s)
        s.pose = g.transform(R, rim + up * (s.length - free))
        s.status, s.insertion, s.bend_deg = SwabStatus.IN_TUBE, free, 0.0
        return f"released {s.id} into tube {s.tube}"
    if _near_slot(w, s):
        s.pose, s.status = w.st.slots[s.slot].copy(), SwabStatus.IN_HOLDER
        return f"released {s.id} back into the holder"
    s.status, s.tube = SwabStatus.DROPPED, None
    return f"dropped {s.id}"


def _near_slot(w: World, s: Swab) -> bool:
    """The head is still inside its own sleeve (lifted less than the sleeve depth, not moved aside)."""
    slot = w.st.slots[s.slot]
    z = slot[:3, 2]
    d = s.tip() - g.apply(slot, [0.0, 0.0, s.length])
    lift = -float(d @ z)
    lateral = float(np.linalg.norm(d + lift * z))
    return lateral < 3.0 and lift < w.st.cfg.holder.sleeve_depth_mm
