"""The guard core: contracts, enforcement, calibration, monitors, change detection, monitor selection.

Pure numpy/scipy: no I/O, no asyncio, no torch, no rerun. Importable alone.
"""
