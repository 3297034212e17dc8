"""Wavefront reconstruction: L-BFGS on phase-diversity images, synthetic data, preprocessing."""
