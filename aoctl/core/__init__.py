"""The core every layer uses: optics (Zernike, pupils, propagation, metrics), the error types, atomic
files, the config file's reading and the display of progress.  It imports nothing of the project above
it (docs/architecture.md, L0)."""
