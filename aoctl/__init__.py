"""aoctl: adaptive-optics control daemon and NCPA calibration for high-power laser facilities."""

__version__ = "0.1.0"
