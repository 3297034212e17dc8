"""The tip/tilt mount's contracts as a test kit (drivers/testkit.py's, for drivers.tiptilt.TipTiltMount).

    import pytest
    from drivers.testkit import run, run_fault
    from drivers.tiptilt_testkit import MOUNT_CHECKS, MOUNT_FAULT_CHECKS

    @pytest.mark.parametrize("check", MOUNT_CHECKS)
    def test_acme_mount(check):
        run(check, lambda: acme_aoctl.make_tiptilt({"port": EMULATOR_PORT}, TipTiltLimits()))

The checks drive the mount within a tenth of its limits' span about their centre, and to its limits'
corners: run them on an emulator or a mount whose beam may move that far.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .errors import DeviceError, NotOpen, OutOfRange
from .testkit import Fault, _error_within, _raises
from .tiptilt import TipTiltMount

MountFactory = Callable[[], TipTiltMount]
POSITION_TOLERANCE = 0.01  # of the limits' span: how near the reported position must be to the one driven


def _near(m: TipTiltMount, share: tuple[float, float]) -> np.ndarray:
    """A position `share` (x, y) of the half-span away from the limits' centre."""
    lim = m.limits
    half = np.array([lim.x_urad[1] - lim.x_urad[0], lim.y_urad[1] - lim.y_urad[0]]) / 2
    return lim.centre + np.asarray(share) * half


def _there(m: TipTiltMount, position: np.ndarray) -> bool:
    lim = m.limits
    span = max(lim.x_urad[1] - lim.x_urad[0], lim.y_urad[1] - lim.y_urad[0])
    return bool(np.abs(m.position() - position).max() <= POSITION_TOLERANCE * span)


def mount_goes_where_it_is_driven_and_to_its_limits(make: MountFactory) -> None:
    m = make()
    m.open()
    for share in ((0.1, -0.1), (-0.1, 0.05), (1.0, 1.0), (-1.0, -1.0)):
        p = _near(m, share)
        m.move_to(p)
        assert _there(m, p), f"driven to {p.tolist()}, the mount reports {m.position().tolist()}"
    assert np.allclose(m.last_position, _near(m, (-1.0, -1.0))), "last_position is not the last one driven"


def mount_refuses_beyond_its_limits_and_stays(make: MountFactory) -> None:
    m = make()
    m.open()
    here = _near(m, (0.1, 0.1))
    m.move_to(here)
    moves = m.moves
    for share in ((1.01, 0.0), (0.0, -1.01)):
        assert _raises(OutOfRange, lambda s=share: m.move_to(_near(m, s))), f"a move to {share} x the half-span"
    assert _raises(OutOfRange, lambda: m.move_to(np.array([np.nan, 0.0]))), "a NaN position was not refused"
    assert _there(m, here) and m.moves == moves, "a refused move moved the mount"


def mount_opens_and_closes_in_any_order(make: MountFactory) -> None:
    m = make()
    m.close()
    m.open()
    m.open()
    p = _near(m, (0.05, 0.05))
    m.move_to(p)
    m.close()
    m.close()
    assert not m.is_open and _raises(NotOpen, lambda: m.move_to(p)), "move_to() after close() must raise NotOpen"
    m.status()  # a closed mount still describes itself
    m.open()
    assert _there(m, p), "reopened, the mount is not where it was left"


MOUNT_CHECKS = (
    mount_goes_where_it_is_driven_and_to_its_limits,
    mount_refuses_beyond_its_limits_and_stays,
    mount_opens_and_closes_in_any_order,
)


def mount_whose_link_fails_is_said_and_works_once_it_is_back(make: MountFactory, fault: Fault) -> None:
    m = make()
    m.open()
    with fault(m):
        error = _error_within(lambda: m.move_to(_near(m, (0.1, 0.0))))
    assert isinstance(error, DeviceError), f"a move on a failed link gave {error!r}, not a DeviceError"
    m.close()
    m.open()
    p = _near(m, (-0.1, 0.1))
    m.move_to(p)
    assert _there(m, p), "after the fault, the mount does not go where it is driven"


MOUNT_FAULT_CHECKS = (mount_whose_link_fails_is_said_and_works_once_it_is_back,)
