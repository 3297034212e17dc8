"""The bimorph high-voltage controller driver: the framed protocol over serial or USB."""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .errors import DeviceError, DeviceFault, DeviceTimeout
from .hv_protocol import ChannelCalibration, HVProtocol, Transport
from .mirror import ElectrodeLayout, MirrorDriver
from .transports import SerialTransport, UsbTransport

log = logging.getLogger("aoctl.drivers.hv")


class HVControllerConfig(BaseModel):
    """config.toml [mirror.driver] for the serial or USB high-voltage controller."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    transport: Literal["serial", "usb"] = "serial"
    port: str = Field("/dev/ttyUSB0", description="serial device or pyserial URL")
    baudrate: int = Field(115200, gt=0)
    vendor_id: int = Field(0x0483, ge=0, le=0xFFFF)
    product_id: int = Field(0x5740, ge=0, le=0xFFFF)
    usb_serial: str | None = None
    timeout_s: float = Field(0.2, gt=0, le=10)
    retries: int = Field(2, ge=0, le=10)
    min_v: float = Field(-300.0, description="output at DAC code 0 (uniform calibration)")
    max_v: float = Field(300.0, description="output at the top DAC code (uniform calibration)")
    dac_bits: int = Field(16, ge=8, le=16)
    offset_v: list[float] | None = Field(None, description="per-channel calibration: volts at code 0")
    volts_per_code: list[float] | None = Field(None, description="per-channel calibration: slope")

    @model_validator(mode="after")
    def _check(self) -> HVControllerConfig:
        if (self.offset_v is None) != (self.volts_per_code is None):
            raise ValueError("give both offset_v and volts_per_code, or neither")
        if not self.min_v < self.max_v:
            raise ValueError("min_v must be below max_v")
        return self


class HVController(MirrorDriver):
    """A bimorph mirror's HV controller; every write is confirmed by the controller's echo."""

    def __init__(
        self,
        config: HVControllerConfig,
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
        self._given_transport = transport
        self.transport: Transport | None = None
        self.protocol: HVProtocol | None = None

    def _do_open(self) -> None:
        c = self.config
        if self._given_transport is not None:
            self.transport = self._given_transport
        elif c.transport == "serial":
            self.transport = SerialTransport(c.port, c.baudrate)
        else:
            self.transport = UsbTransport(c.vendor_id, c.product_id, serial_number=c.usb_serial)
        self.protocol = HVProtocol(self.transport, self.layout.n_electrodes, c.timeout_s, c.retries)
        faults = self.protocol.status_bits()
        if faults:
            raise DeviceFault(f"HV controller reports: {', '.join(faults)}")

    def _do_close(self) -> None:
        if self.transport is not None:
            self.transport.close()
        self.transport = self.protocol = None

    def write(self, volts: np.ndarray) -> None:
        self._check_open()
        codes = self.calibration.to_codes(volts)
        try:
            self.protocol.set_codes(codes)
        except (DeviceTimeout, DeviceFault) as e:
            held = self._held_codes()
            if held is None:
                raise type(e)(f"{e}; read-back failed too: the controller's state is unknown") from None
            if np.array_equal(held, codes):
                log.warning("HV controller: %s, but read-back shows the whole vector applied", e)
                return
            raise type(e)(f"{e}; the controller did not apply this vector (read-back differs)") from None

    def _held_codes(self) -> np.ndarray | None:
        try:
            return self.protocol.read_codes()
        except DeviceError:
            return None

    def read_back(self) -> np.ndarray:
        self._check_open()
        return self.calibration.to_volts(self.protocol.read_codes())

    def status(self) -> dict[str, Any]:
        out = super().status()
        out["transport"] = self.config.transport
        if self.is_open:
            try:
                out["faults"] = self.protocol.status_bits()
            except DeviceError as e:
                out["faults"] = [f"status unavailable: {e}"]
        return out
