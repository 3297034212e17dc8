"""Checks of a bench before a calibration trusts it, the mirror and both cameras together: a procedure
(it drives the mirror through its channels and the loop, and leaves both as it found them).

What the independent benches showed matters, measured on the devices as they are (the driver
kit, drivers/testkit.py, checks each device alone):

- the mirror moves what each camera sees: the diversity's defocus, made by the loop, changes the
  WFS slopes and the focal spot's sharpness (its peak over its light, which pointing jitter does
  not change) far beyond their frame-to-frame noise;
- how much tip/tilt and defocus the mirror can make within its safety limits, from where the
  loop holds it (its interaction matrix), against what registration and the diversity need;
- a frame grabbed right after a write shows the written state (settling, and no stale buffered
  frames): a step on the mirror, one plain grab, against the same after a long wait;
- each camera's signal follows its reported exposure (the frame's sum at three exposures).

Each check gives one figure, the limit it is held to and a line that says what it means.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import BaseModel, ConfigDict

from drivers.camera import Camera, Frame

from .calibration_settings import CalibrationSettings
from .loop import ClosedLoop
from .planning import LAMBDA_D_PER_WAVE, mount_probe_reach, plan_change, registration_shape_probes, tilt_probes
from .registration import MIN_PROBE_WAVES, PROBE_WAVES, probe_stroke
from .settle import grab_settled
from .shape_registration import MIN_SHAPE_WAVES, SHAPE_PROBE_WAVES, registers_by_shapes, shape_stroke

SEEN_RATIO = 5.0  # the diversity's change against frame-to-frame noise (RMS ratio) a camera must see
SETTLED_SHARE = 0.95  # of a step, the first frame grabbed after the write must show
EXPOSURE_TOLERANCE = 0.1  # the signal's ratio at two exposures against theirs
STEP_SHARE = 0.1  # the settling step: this share of the range from safe_v to the nearer limit, every electrode
ASK_WAVES = 5.0  # the stroke asked of the mirror (far beyond what a bimorph makes): it makes what it can
WAIT_S = 0.5  # the settling check's long wait beyond the driver's settle_s


class BenchCheck(BaseModel):
    """One check: its figure against its limit."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    passed: bool
    figure: float
    limit: float
    unit: str
    says: str


class BenchReport(BaseModel):
    """Every check of one bench, and the strokes measured (waves)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    checks: list[BenchCheck]
    tip_tilt_stroke_waves: list[float]  # +tip, -tip, +tilt, -tilt (registration.PROBE_ORDER)
    defocus_stroke_waves: list[float]  # +, -

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


def _slopes(loop: ClosedLoop, frame: Frame) -> np.ndarray:
    slopes, valid = loop.wfs.measure(frame.pixels).stacked()
    return np.where(valid, slopes, 0.0)


def _sharpness(frame: Frame) -> np.ndarray:
    """(1,) the focal spot's peak over its whole light, above the median pixel (the background): what a
    defocus changes, and the beam's pointing (which moves the spot from frame to frame) does not."""
    p = frame.pixels.astype(float) - float(np.median(frame.pixels))
    return np.array([p.max() / max(float(p.sum()), 1e-12)])


def _seen(name: str, moved: float, noise: float) -> BenchCheck:
    ratio = moved / max(noise, 1e-12)
    return BenchCheck(
        name=name, passed=ratio >= SEEN_RATIO, figure=ratio, limit=SEEN_RATIO, unit="x noise",
        says=f"the diversity's defocus changes it {ratio:.0f} x its frame-to-frame noise"
        + ("" if ratio >= SEEN_RATIO else ": this camera does not see what the mirror does"),
    )  # fmt: skip


def mirror_moves_what_the_cameras_see(
    loop: ClosedLoop, focal: Camera, settings: CalibrationSettings
) -> list[BenchCheck]:
    """The loop made to hold 0 (twice: the noise), -d and +d of Noll 4 (the diversity's outer planes)."""
    mirror = loop.channels.mirror
    reference = loop.reference.copy()
    d = max(abs(a) for a in settings.diversity)
    seen: dict[float, list[tuple[np.ndarray, np.ndarray]]] = {}
    try:
        for alpha in (0.0, -d, d):
            r = reference.copy()
            r[3] += alpha
            loop.set_reference(r)
            loop.converge()
            seen[alpha] = [
                (_slopes(loop, grab_settled(loop.camera, mirror)[0]), _sharpness(grab_settled(focal, mirror)[0]))
                for _ in range(2)
            ]
    finally:
        loop.set_reference(reference)
        loop.converge()
    rms = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2)))  # noqa: E731
    (s0, f0), (s1, f1) = seen[0.0]
    # each outer plane against focus (+d against -d would not do: a defocus's focal image is the same either way)
    moved_wfs = min(rms(seen[a][0][0], s0) for a in (-d, d))
    moved_focal = min(rms(seen[a][0][1], f0) for a in (-d, d))
    return [_seen("the WFS sees the mirror", moved_wfs, rms(s0, s1)),
            _seen("the focal camera sees the mirror", moved_focal, rms(f0, f1))]  # fmt: skip


def _made(waves: float) -> str:
    return f"{ASK_WAVES:g} waves or more" if waves >= 0.99 * ASK_WAVES else f"{waves:.3f} waves"


def strokes(loop: ClosedLoop, settings: CalibrationSettings) -> tuple[list[float], list[float], list[BenchCheck]]:
    """Tip/tilt (registration's probes) and defocus (waves, each way) the mirror can make within its limits
    from where the loop holds it, and the checks against what registration and the diversity need."""
    if loop.mount_holds_tilt:  # the mount makes the tilt (aoctl/control/tiptilt.py), from where it stands
        tilt = np.minimum(mount_probe_reach(loop), ASK_WAVES)
        maker = "the tip/tilt mount"
    else:
        tilt = probe_stroke(tilt_probes(loop, loop.reference, settings.modes, ASK_WAVES))
        maker = "the mirror"
    defocus = []
    for sign in (1.0, -1.0):
        ask = np.zeros(4)
        ask[3] = sign * ASK_WAVES
        defocus.append(sign * float(plan_change(loop, ask, 4).change[3]))
    need = max(abs(a) for a in settings.diversity)
    least_defocus = float(np.min(defocus))
    checks = [
        _registration_stroke(loop, settings, float(np.min(tilt)), maker),
        BenchCheck(
            name="defocus stroke", passed=least_defocus >= need, figure=least_defocus, limit=need, unit="waves",
            says=f"the mirror makes {_made(least_defocus)} of defocus each way within its limits; the diversity "
            f"asks {need:g}",
        ),
    ]  # fmt: skip
    return tilt.tolist(), defocus, checks


def _registration_stroke(loop: ClosedLoop, settings: CalibrationSettings, least_tilt: float, maker: str) -> BenchCheck:
    """What the focal registration's probes can make: tip/tilt (the mount's, or the mirror's where it makes it
    pure enough), else the shape probes' astigmatism and coma (shape_registration.py)."""
    said = f"{maker} makes {_made(least_tilt)} ({least_tilt * LAMBDA_D_PER_WAVE:.2f} lambda/D) of tip/tilt each way"
    optional = "" if settings.register_focal else " (register_focal = false: not needed)"
    by_tilt = loop.mount_holds_tilt or not registers_by_shapes(
        tilt_probes(loop, loop.reference, settings.modes, PROBE_WAVES)
    )
    if by_tilt:
        passed = least_tilt >= MIN_PROBE_WAVES
        return BenchCheck(
            name="registration stroke", passed=passed or not settings.register_focal, figure=least_tilt,
            limit=MIN_PROBE_WAVES, unit="waves",
            says=f"{said} within its limits; focal registration by tip/tilt needs {MIN_PROBE_WAVES:g}" + optional,
        )  # fmt: skip
    comas, shapes, _ = registration_shape_probes(loop, loop.reference, settings.modes, settings.diversity)
    least = shape_stroke(comas, shapes)
    return BenchCheck(
        name="registration stroke", passed=least >= MIN_SHAPE_WAVES or not settings.register_focal, figure=least,
        limit=MIN_SHAPE_WAVES, unit="waves",
        says=f"{said}, weak or with other shapes: focal registration goes by shapes, whose probes make {least:.3f} "
        f"of the {SHAPE_PROBE_WAVES:g} waves of astigmatism and coma they ask; they need {MIN_SHAPE_WAVES:g}"
        + optional,
    )  # fmt: skip


def frames_after_a_write_show_it(loop: ClosedLoop, focal: Camera) -> list[BenchCheck]:
    """A step of every electrode, one plain grab of each camera right after the write, against the same after
    the driver's settling time and WAIT_S more; the share of the step the first frames show."""
    channels = loop.channels
    mirror = channels.mirror
    lim = mirror.command_limits
    before = channels.get("calibration")
    now = channels.total()
    # one step of every electrode alike (their neighbours' differences kept), towards the side with room: a loop
    # that holds the mirror near a limit is not stepped beyond it
    up, down = lim.max_v - float(now.max()), float(now.min()) - lim.min_v
    size = min(STEP_SHARE * min(lim.max_v - lim.safe_v, lim.safe_v - lim.min_v), max(up, down))
    step = np.full(mirror.n_electrodes, size if up >= down else -size)
    cameras = (("WFS", loop.camera, lambda f: _slopes(loop, f)), ("focal camera", focal, _sharpness))
    out = []
    for name, camera, look in cameras:
        try:
            base = look(grab_settled(camera, mirror)[0])
            channels.set("calibration", before + step)
            first = look(camera.grab())
            time.sleep(mirror.driver.settle_s + WAIT_S)
            late = look(grab_settled(camera, mirror)[0])
        finally:
            channels.set("calibration", before)
        change = late - base
        share = float(np.sum((first - base) * change) / max(float(np.sum(change**2)), 1e-12))
        ok = share >= SETTLED_SHARE
        out.append(BenchCheck(
            name=f"the {name} frame after a write", passed=ok, figure=share, limit=SETTLED_SHARE, unit="of the step",
            says=f"the first frame grabbed after a {step[0]:+.1f} V step shows {share:.0%} of it"
            + ("" if ok else ": it was exposed before the mirror settled, or the camera delivers old frames"),
        ))  # fmt: skip
    return out


def signal_follows_exposure(loop: ClosedLoop, focal: Camera) -> list[BenchCheck]:
    """Each camera at three exposures a factor 2 apart, the longest its own (or twice it where that stays
    below 40 % of full scale): the rises of the frame's sum between them against the reported exposures'.
    Rises, not sums, so that a constant (bias, read noise clipped at 0) cancels."""
    mirror = loop.channels.mirror
    out = []
    for name, camera in (("WFS", loop.camera), ("focal camera", focal)):
        start = camera.settings.exposure_s
        try:
            peak = grab_settled(camera, mirror)[0]
            top = start * 2 if peak.pixels.max() < 0.4 * peak.saturation_level else start
            frames = []
            for exposure_s in (top / 4, top / 2, top):
                camera.configure(exposure_s=exposure_s)
                frames.append(grab_settled(camera, mirror)[0])
        finally:
            camera.configure(exposure_s=start)
        sums = [float(np.sum(f.pixels, dtype=float)) for f in frames]
        times = [f.exposure_s for f in frames]
        ratio = ((sums[2] - sums[1]) / max(sums[1] - sums[0], 1e-12)) / ((times[2] - times[1]) / (times[1] - times[0]))
        ok = abs(ratio - 1) <= EXPOSURE_TOLERANCE
        out.append(BenchCheck(
            name=f"the {name} signal follows its exposure", passed=ok, figure=ratio, limit=EXPOSURE_TOLERANCE,
            unit="of the exposures' ratio",
            says=f"{times[0] * 1e3:.3g}, {times[1] * 1e3:.3g}, {times[2] * 1e3:.3g} ms: the signal rose {ratio:.2f} x "
            "as the exposures say" + ("" if ok else ": the camera does not apply (or misreports) its exposure"),
        ))  # fmt: skip
    return out


def check_bench(loop: ClosedLoop, focal: Camera, settings: CalibrationSettings) -> BenchReport:
    """Every check, on a loop whose interaction matrix is measured and which holds its reference."""
    if loop.control is None:
        raise RuntimeError("measure the interaction matrix first")
    tilt, defocus, stroke_checks = strokes(loop, settings)
    checks = (
        mirror_moves_what_the_cameras_see(loop, focal, settings)
        + stroke_checks
        + frames_after_a_write_show_it(loop, focal)
        + signal_follows_exposure(loop, focal)
    )
    return BenchReport(checks=checks, tip_tilt_stroke_waves=tilt, defocus_stroke_waves=defocus)
