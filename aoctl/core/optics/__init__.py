"""Optics core: Zernike polynomials, pupils, focal-plane propagation, metrics (numpy/torch only)."""
