"""Electrode layouts of simulated plates beyond the default 48 (drivers.mirror.ElectrodeLayout's)."""

from __future__ import annotations

from drivers.mirror import ElectrodeLayout, Ring


def dense_plate_layout() -> ElectrodeLayout:
    """111 electrodes: six rings of 6, 12, 16, 20, 26 segments over the 100 mm aperture and 30 on the rim
    beyond it, plus the solid one; a plate for calibrations of 100 Noll modes (issue 35, item 4). Not
    optimised: ring widths of about 10 mm, counts that grow with the circumference."""
    return ElectrodeLayout(
        rings=(
            Ring(inner_mm=0, outer_mm=12, count=6),
            Ring(inner_mm=12, outer_mm=22, count=12, angle0_deg=15),
            Ring(inner_mm=22, outer_mm=31, count=16),
            Ring(inner_mm=31, outer_mm=40, count=20, angle0_deg=9),
            Ring(inner_mm=40, outer_mm=50, count=26),
            Ring(inner_mm=50, outer_mm=60, count=30, angle0_deg=6),
        ),
        solid=1,
    )
