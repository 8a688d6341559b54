"""Health monitors: one class per family behind one interface and registry (base.py: ChunkView, MonitorFamily,
@register, MonitorSet, offline_metrics); the action-stream family (action_stream.py, its compiled twin
action_stream_numba.py), the thresholds (config.py) and the spectral kernels (spectral.py).
"""
