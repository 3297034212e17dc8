"""The bimorph high-voltage controller driver: the framed protocol over serial or USB.

Opening a protocol-v2 controller (docs/hv_protocol.md, "Opening"): VERSION, STATUS (any
fault refuses, the event bits "watchdog expired" and "power-on reset" are reported and
cleared), disarm if a previous host left it armed, install and read back the firmware limits
(the safety limits in codes), start the watchdog, arm, then a heartbeat thread keeps the
idle link alive.  A v1 controller (no VERSION) is accepted only with `allow_no_watchdog`.

About 320 lines: the open handshake (docs/hv_protocol.md, steps 1-6) is one sequence, kept whole so a
reviewer can check it against the protocol page line by line.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .dac import ChannelCalibration
from .errors import DeviceError, DeviceFault, DeviceTimeout
from .heartbeat import Heartbeat
from .hv_frames import (
    EVENT_BITS,
    FAULT_BITS,
    FAULT_POWER_ON,
    FLAG_ARMED,
    FLAG_RAMPING,
    TABLE_HIGH,
    TABLE_LOW,
    TABLE_NAMES,
    TABLE_PAIRS,
    TABLE_SAFE,
    TABLE_SCALARS,
)
from .hv_inherit import HeldState, bring_down
from .hv_protocol import MAX_ELECTRODES, V1, ControllerVersion, HVProtocol, NakError, Transport, named_bits
from .mirror import ElectrodeLayout, FirmwareLimits, MirrorDriver
from .transports import SerialTransport, UsbTransport

log = logging.getLogger("aoctl.drivers.hv")


class HVControllerOptions(BaseModel):
    """config.toml [mirror] options for the serial or USB high-voltage controller."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    transport: Literal["serial", "usb"] = "serial"
    port: str = Field("/dev/ttyUSB0", description="serial device or pyserial URL")
    baudrate: int = Field(115200, gt=0)
    vendor_id: int = Field(0x0483, ge=0, le=0xFFFF)
    product_id: int = Field(0x5740, ge=0, le=0xFFFF)
    usb_serial: str | None = None
    timeout_s: float = Field(0.5, gt=0, le=10, description="per try, beyond the frames' line time")
    retries: int = Field(2, ge=0, le=10)
    inter_byte_s: float = Field(0.05, gt=0, le=1, description="silence that ends an unfinished reply")
    watchdog_s: float = Field(2.0, ge=0.05, le=60, description="the controller ramps to safe after this silence")
    allow_no_watchdog: bool = Field(False, description="accept a protocol-v1 controller (no watchdog, no limits)")
    min_v: float = Field(-300.0, description="output at DAC code 0 (uniform calibration)")
    max_v: float = Field(300.0, description="output at the top DAC code (uniform calibration)")
    dac_bits: int = Field(16, ge=8, le=16)
    offset_v: list[float] | None = Field(None, description="per-channel calibration: volts at code 0")
    volts_per_code: list[float] | None = Field(None, description="per-channel calibration: slope")

    @model_validator(mode="after")
    def _check(self) -> HVControllerOptions:
        if (self.offset_v is None) != (self.volts_per_code is None):
            raise ValueError("give both offset_v and volts_per_code, or neither")
        if not self.min_v < self.max_v:
            raise ValueError("min_v must be below max_v")
        if self.watchdog_s <= 2 * self.timeout_s:
            raise ValueError("watchdog_s must exceed twice timeout_s (a lost request and a drain are that silent)")
        return self


class HVController(MirrorDriver):
    """A bimorph mirror's HV controller; every write is confirmed by the controller's echo."""

    def __init__(
        self,
        config: HVControllerOptions,
        layout: ElectrodeLayout | None = None,
        transport: Transport | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.layout = layout or ElectrodeLayout()
        n = self.layout.n_electrodes
        if config.offset_v is not None:
            if len(config.offset_v) != n or len(config.volts_per_code) != n:
                raise ValueError(f"the calibration needs {n} channels")
            self.calibration = ChannelCalibration(config.offset_v, config.volts_per_code, config.dac_bits)
        else:
            self.calibration = ChannelCalibration.uniform(n, config.min_v, config.max_v, config.dac_bits)
        bottom = self.calibration.to_volts(np.zeros(n))
        top = self.calibration.to_volts(np.full(n, self.calibration.max_code))
        # the range every channel can reach
        self.voltage_range = (float(np.minimum(bottom, top).max()), float(np.maximum(bottom, top).min()))
        self.resolution_v = self.calibration.lsb_v
        self._given_transport = transport
        self.transport: Transport | None = None
        self.protocol: HVProtocol | None = None
        self.version: ControllerVersion | None = None
        self.heartbeat: Heartbeat | None = None
        self.firmware_limits: FirmwareLimits | None = None
        self.armed: bool | None = None

    # --- open / close ------------------------------------------------------------------
    def install_limits(self, limits: FirmwareLimits) -> None:
        self.firmware_limits = limits

    def _do_open(self) -> None:
        c = self.config
        if self._given_transport is not None:
            self.transport = self._given_transport
        elif c.transport == "serial":
            self.transport = SerialTransport(c.port, c.baudrate)
        else:
            self.transport = UsbTransport(c.vendor_id, c.product_id, serial_number=c.usb_serial)
        baud = c.baudrate if c.transport == "serial" else None
        self.protocol = HVProtocol(self.transport, self.n_electrodes, c.timeout_s, c.retries, baud, c.inter_byte_s)
        try:
            self.protocol.resync()
            self._handshake()
        except BaseException:
            self._do_close()
            raise

    def _handshake(self) -> None:
        p, c = self.protocol, self.config
        self.version = v = p.version()
        if v is V1 or not (v.watchdog and v.firmware_limits and v.arm):
            if not c.allow_no_watchdog:
                raise DeviceFault(
                    f"HV controller speaks protocol {v.major}.{v.minor} without watchdog, firmware limits or arming: "
                    "refused (set allow_no_watchdog = true in [mirror] options to accept it)"
                )
            log.warning("HV controller protocol %d.%d: no watchdog; the mirror holds its voltages if aoctl dies",
                        v.major, v.minor)  # fmt: skip
            self._check_faults(p.status().fault_bits, clear=False)
            return
        if v.major > 2:
            raise DeviceFault(f"HV controller speaks protocol {v.major}.{v.minor}; this aoctl knows up to 2.x")
        if v.electrodes != self.n_electrodes:
            raise DeviceFault(
                f"HV controller drives {v.electrodes} electrodes; [mirror.layout] has {self.n_electrodes}"
            )
        if v.max_reply_ms / 1000 > c.timeout_s:
            log.warning("HV controller may take %d ms to answer; timeout_s raised from %g s", v.max_reply_ms,
                        c.timeout_s)  # fmt: skip
            p.timeout_s = 1.25 * v.max_reply_ms / 1000
        status = p.status()
        self._check_faults(status.fault_bits, clear=True)
        watchdog_ms = round(c.watchdog_s * 1000)
        ramp_ms = self._ramp_interval_ms()
        flags = status.flag_bits or 0
        if flags & FLAG_RAMPING:
            log.warning("HV controller: a firmware ramp was running at open, in its own steps (protocol 2 has no "
                        "command to stop it): waited for its end")  # fmt: skip
        elif flags & FLAG_ARMED:  # an earlier host left it armed: its disarm ramp must not break our limits
            held = HeldState.read(p)
            log.warning("HV controller was still armed at open (watchdog %s, its step limit %d codes)",
                        f"{held.watchdog_ms} ms" if held.watchdog_ms else "off", held.max_step)  # fmt: skip
            bring_down(p, held, self.limit_tables(), ramp_ms / 1000, watchdog_ms, ramp_ms)
        p.arm(False)  # the limit tables can only be set while disarmed
        self._wait_ramp()
        self._install_tables()
        held = p.set_watchdog(watchdog_ms, ramp_ms)
        if list(held) != [watchdog_ms, ramp_ms]:
            raise DeviceFault(f"HV controller holds watchdog {list(held)}, set {[watchdog_ms, ramp_ms]}")
        self.armed = p.arm(True)
        if not self.armed:
            raise DeviceFault("HV controller did not arm")
        self.heartbeat = Heartbeat(p.heartbeat, lambda: p.last_exchange, c.watchdog_s / 4, "hv", self.lease).start()

    def _check_faults(self, bits: int, clear: bool) -> None:
        names = named_bits(bits, FAULT_BITS, "unknown fault bit")
        refusing = [name for b, name in names if b not in EVENT_BITS or not clear]
        if refusing:
            raise DeviceFault(f"HV controller reports: {', '.join(refusing)}")
        if names:
            level = logging.INFO if bits == FAULT_POWER_ON else logging.WARNING  # power-on alone: news, no worry
            log.log(level, "HV controller reports at open: %s (cleared)", ", ".join(n for _, n in names))
            left = self.protocol.clear(bits)
            if left:
                still = ", ".join(n for _, n in named_bits(left, FAULT_BITS, "unknown fault bit"))
                raise DeviceFault(f"HV controller could not clear: {still}")

    def _wait_ramp(self, limit_s: float = 60.0) -> None:
        deadline = time.monotonic() + limit_s
        while (self.protocol.status().flag_bits or 0) & FLAG_RAMPING:
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"HV controller still ramping to its safe codes after {limit_s:g} s")
            time.sleep(0.02)

    def _ramp_interval_ms(self) -> int:
        interval = self.firmware_limits.step_interval_s if self.firmware_limits else 0.005
        return max(1, round(interval * 1000))

    def _install_tables(self) -> None:
        for table, values in self.limit_tables().items():
            held = self.protocol.set_table(table, values)
            if held[0] != table or not np.array_equal(held[1:], values):
                raise DeviceFault(f"HV controller holds other {TABLE_NAMES[table]} than were set")

    def limit_tables(self) -> dict[int, np.ndarray]:
        """The firmware limits in DAC codes: never tighter than the safety layer's limits in volts."""
        cal, fl = self.calibration, self.firmware_limits
        n = self.n_electrodes
        if fl is None:  # the driver used on its own: the DAC range, no step or neighbour limit
            log.debug("HV controller opened without safety limits: firmware limits are the DAC range")
            full = np.full(n, cal.max_code)
            return {TABLE_SCALARS: np.array([cal.max_code, cal.max_code]), TABLE_LOW: np.zeros(n, int),
                    TABLE_HIGH: full, TABLE_SAFE: cal.to_codes(np.zeros(n) + np.clip(0.0, *self.voltage_range)),
                    TABLE_PAIRS: np.zeros(0, int)}  # fmt: skip
        low, high = cal.code_window(fl.min_v, fl.max_v)
        safe = np.clip(cal.to_codes(np.full(n, fl.safe_v)), low, high)
        step = int(np.floor(fl.max_step_v / np.min(np.abs(cal.volts_per_code)) + 1e-6))
        pairs = np.asarray(fl.pairs, int).reshape(-1, 2)
        if len(pairs) > MAX_ELECTRODES:
            raise DeviceFault(f"the layout has {len(pairs)} neighbour pairs; the controller's table holds "
                              f"{MAX_ELECTRODES}")  # fmt: skip
        neighbour = cal.neighbour_codes(fl.min_v, fl.max_v, fl.max_neighbour_delta_v, pairs)
        top = cal.max_code
        return {
            TABLE_SCALARS: np.array([min(max(step, 1), top), min(max(neighbour, 1), top)]),
            TABLE_LOW: low,
            TABLE_HIGH: high,
            TABLE_SAFE: safe,
            TABLE_PAIRS: pairs[:, 0] << 8 | pairs[:, 1],
        }

    def _do_close(self) -> None:
        if self.heartbeat is not None:
            self.heartbeat.stop()
            self.heartbeat = None
        if self.protocol is not None and self.armed:
            try:
                self.armed = self.protocol.arm(False)  # the safety layer ramped to safe before
            except DeviceError as e:
                log.error("HV controller: could not disarm at close (%s); its watchdog will", e)
        if self.transport is not None:
            self.transport.close()
        self.transport = self.protocol = None

    # --- commands ----------------------------------------------------------------------
    def quantize(self, volts: np.ndarray) -> np.ndarray:
        return self.calibration.to_volts(self.calibration.to_codes(volts))

    def write(self, volts: np.ndarray) -> None:
        self._check_open()
        codes = self.calibration.to_codes(volts)
        try:
            self.protocol.set_codes(codes)
        except NakError as e:  # refused, not applied; say why from STATUS
            raise self._refusal(e) from None
        except (DeviceTimeout, DeviceFault) as e:
            held = self._held_codes()
            if held is None:
                raise type(e)(f"{e}; read-back failed too: the controller's state is unknown") from None
            if np.array_equal(held, codes):
                log.warning("HV controller: %s, but read-back shows the whole vector applied", e)
                return
            raise type(e)(f"{e}; the controller did not apply this vector (read-back differs)") from None

    def _refusal(self, e: NakError) -> DeviceFault:
        """The error for a refused SET: a controller reset since open is said as such (it lost this host's
        tables and watchdog and is disarmed: only a new open, with its whole handshake, may arm it)."""
        try:
            s = self.protocol.status()
        except DeviceError as why:
            return DeviceFault(f"{e} (STATUS unavailable: {why})")
        if s.fault_bits & FAULT_POWER_ON and self.version is not None and self.version.major >= 2:
            self.armed = False
            return DeviceFault(
                "HV controller was reset (power-on reset) since it was opened: it is disarmed, with its power-up "
                "tables and no watchdog; close the mirror and open it again"
            )
        faults = ", ".join(s.faults) or "no faults"
        flags = f"; {', '.join(s.flags) or 'disarmed'}" if s.flag_bits is not None else ""
        return DeviceFault(f"{e} (STATUS: {faults}{flags})")

    def _held_codes(self) -> np.ndarray | None:
        try:
            return self.protocol.read_codes()
        except DeviceError:
            return None

    def read_back(self) -> np.ndarray:
        self._check_open()
        return self.calibration.to_volts(self.protocol.read_codes())

    def safety_report(self) -> dict[str, Any]:
        v = self.version
        hb = self.heartbeat
        return {
            "protocol": None if v is None else f"{v.major}.{v.minor}",
            "watchdog_s": self.config.watchdog_s if v is not None and v.watchdog else None,
            "firmware_limits": bool(v is not None and v.firmware_limits),
            "armed": self.armed,
            "heartbeat_error": None if hb is None else hb.error,
            "heartbeat_lapsed": None if hb is None else hb.lapsed,
        }

    def status(self) -> dict[str, Any]:
        out = super().status()
        out["transport"] = self.config.transport
        out |= self.safety_report()
        if self.is_open:
            try:
                s = self.protocol.status()
                out["faults"], out["flags"] = s.faults, s.flags
            except DeviceError as e:
                out["faults"] = [f"status unavailable: {e}"]
            c = self.protocol.counters
            out["link"] = {"requests": c.requests, "retries": c.retries, "stale_replies": c.stale_replies,
                           "naks": {str(k): v for k, v in c.naks.items()}}  # fmt: skip
        return out
