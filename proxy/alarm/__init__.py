"""The alarm: CUSUM detectors and ARLs (cusum.py), the episode-calibrated alarm (episode_alarm.py), a guard's
detectors (detectors.py) and the compiled observer of p-values, soft-tier counts and alarm statistics (observer.py,
numba_kernels.py).
"""
