"""Control: the paper's maths and the objects that run it every cycle.

``model`` (eq. (1), Ψ, Φ, Δ), ``design`` (Riccati, Gramian, δ(0), the nominal trajectory:
pure functions), ``reference``, ``estimators`` (Levant differentiator, super-twisting
observer), ``filtering`` (Levant & Livne's filtering differentiator), ``kalman``, and
``controller`` (ISMC, [18]'s ISM with sign). No I/O, no clock, no HAL backend: a controller
takes a :class:`hal.base.Measurement` and returns volts.
"""
