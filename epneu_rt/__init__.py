"""epneu-rt: real-time ISMC controller for an electropneumatic test bench.

Implements Chalanga & Plestan, "Third order sliding mode control with a
predefined convergence time: application to an electropneumatic actuator",
with the errata documented in ``docs/control.md``.
"""
__version__ = "0.1.0"

from . import _build  # noqa: E402

_build.install()  # compiled or pure hot-path modules (setup.py): chosen before any is imported
