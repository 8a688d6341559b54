"""Enforcement of a contract's hard tier: the modes (modes.py), the Enforcer (enforcer.py), violation records
(violations.py); the numpy reference kernels (numpy_kernels.py) and their compiled twins (numba_kernels.py).
"""
