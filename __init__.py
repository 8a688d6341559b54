"""SafeContract: a runtime safety proxy for robot policies.

Importing this package is light (no numpy import even); the guard core is `safecontract.proxy`.
"""

from safecontract._version import __version__

__all__ = ["__version__"]
