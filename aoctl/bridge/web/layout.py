"""The mirror's electrodes as the page draws them: each one's centre and outline, mm on the mirror."""

from __future__ import annotations

import math

from drivers.mirror import ElectrodeLayout

ARC_POINTS = 12  # points per arc of an outline


def electrode_geometry(layout: ElectrodeLayout) -> dict:
    """x, y (mm) of each electrode's marker, in electrode order (a solid electrode at the centre), and
    the segments' outlines as one polyline with null between segments."""
    xs, ys, ox, oy = [], [], [], []
    for r0, r1, a0, a1 in layout.segments():
        r, a = (r0 + r1) / 2, (a0 + a1) / 2
        xs.append(r * math.cos(a))
        ys.append(r * math.sin(a))
        arc = [a0 + (a1 - a0) * k / ARC_POINTS for k in range(ARC_POINTS + 1)]
        ring = [(r1 * math.cos(t), r1 * math.sin(t)) for t in arc]
        ring += [(r0 * math.cos(t), r0 * math.sin(t)) for t in reversed(arc)]
        ring.append(ring[0])
        ox += [round(p[0], 2) for p in ring] + [None]
        oy += [round(p[1], 2) for p in ring] + [None]
    xs += [0.0] * layout.solid
    ys += [0.0] * layout.solid
    return {
        "x": xs,
        "y": ys,
        "solid": layout.solid,
        "outline_x": ox,
        "outline_y": oy,
        "aperture_radius_mm": layout.aperture_diameter_mm / 2,
    }
