"""The bench's flow polynomials (PHI, PSI_PLUS, PSI_MINUS): ``plant.phi``/``psi_*``'s defaults."""
from __future__ import annotations

# --- bench flow polynomials -------------------------------------------------
# Source: the Siconos tutorials' model of the same Nantes bench
# (siconos-tutorials, examples/control/SMC/electro_pneumatic_nantesPlugin),
# written there as dp/dt = (C/V)[phi_s + psi_s u] - k S v p / V with
# C = 133.641661725 and p in Pa. Eq. (1) writes krT/V [phi + psi u - S p v/(rT)],
# so phi = phi_s * C/(k r T) (mass flow, kg/s; psi in kg/s/V). Highest power first.
SICONOS_C = 133.641661725
_SCALE = SICONOS_C / (1.2 * 287.0 * 293.0)
_PHI_S = [6.95536270702858e-32, -1.54181893025638e-25, 1.21454472133664e-19,
          -4.47823017035973e-14, 6.78962532904015e-9, 8.53342339766871e-5]
_PSI_PLUS_S = [-1.10088063828155e-27, 1.96424682992079e-21, -1.36184599900831e-15,
               4.32959552123787e-10, -6.27567493976828e-5, 14.462054466034]
_PSI_MINUS_S = [6.42465433109007e-28, -1.38377833290208e-21, 1.14855459001783e-15,
                -4.59203872247267e-10, 1.05066798974752e-4, -6.59951125132568]
PHI = [c * _SCALE for c in _PHI_S]
PSI_PLUS = [c * _SCALE for c in _PSI_PLUS_S]
PSI_MINUS = [c * _SCALE for c in _PSI_MINUS_S]
