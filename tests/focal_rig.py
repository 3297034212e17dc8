"""A focal camera for tests: turned, mirrored or at another pixel scale, rendered by the project's own
propagator from the wavefront it would see (tests/test_registration.py, tests/test_strehl_estimate.py)."""

import math

import numpy as np
import torch

from aoctl.core.optics.propagation import Propagator
from aoctl.core.optics.pupil import Pupil, PupilSpec
from aoctl.core.optics.zernike import zernike_basis

N_PUPIL = 64
SHAPE = (128, 128)


class Camera:
    """Images of `aberration` (Noll 1.., waves) + a probe, as a camera turned by `turn_deg`, mirrored in x
    and at `pixel_scale` sees them: the wavefront sampled at M^-1 (x, y), rendered by the project's own
    propagator (the independent check of the mapping is the comparison with the aligned image)."""

    def __init__(self, turn_deg=0.0, flip=False, pixel_scale=0.25, aberration=None, background=10.0):
        self.pupil = Pupil(PupilSpec(n_pixels=N_PUPIL))
        t = math.radians(turn_deg)
        m = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]) @ np.diag([-1.0 if flip else 1.0, 1])
        inv = np.linalg.inv(m)
        x = inv[0, 0] * self.pupil.x + inv[0, 1] * self.pupil.y
        y = inv[1, 0] * self.pupil.x + inv[1, 1] * self.pupil.y
        self.basis = zernike_basis(15, x, y)
        self.aberration = np.zeros(15) if aberration is None else np.asarray(aberration, float)
        self.propagator = Propagator(N_PUPIL, SHAPE, pixel_scale)
        self.background = background

    def image(self, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The image and the tip/tilt a WFS would have measured (here: exactly what was applied)."""
        return self.render(delta), np.asarray(delta[1:3], float)

    def render(self, delta: np.ndarray) -> np.ndarray:
        c = self.aberration.copy()
        n = min(len(c), len(delta))
        c[:n] += np.asarray(delta, float)[:n]
        w = np.tensordot(c, self.basis, 1)
        field = self.pupil.amplitude * np.exp(2j * np.pi * w)
        e = self.propagator(torch.as_tensor(field, dtype=torch.complex64))
        i = (e.real**2 + e.imag**2).numpy().astype(float)
        return 3000 * i / i.max() + self.background
