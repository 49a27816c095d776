"""
The ship and its wave gauges: the scaled KCS of the paper (Table 1), gauges of its Fig. 6.

Frame: base_link, origin amidships (Lpp/2) on the centreline at the calm waterline; x forward,
y to port, z up (REP-103).
"""

from dataclasses import dataclass

GRAVITY = 9.81  # m/s^2
WATER_DENSITY = 1000.0  # kg/m^3, fresh water of a towing tank


@dataclass(frozen=True)
class Ship:
    """Principal particulars at model scale (scale 1:31.599)."""

    lpp: float = 7.2786  # m, length between perpendiculars
    beam: float = 1.019  # m, at the waterline
    draft: float = 0.3418  # m
    depth: float = 0.6013  # m
    displacement: float = 1.649  # m^3
    lcg_from_aft: float = 3.532  # m
    kxx_over_beam: float = 0.40  # roll radius of gyration / B
    kzz_over_lpp: float = 0.26  # yaw radius of gyration / Lpp
    speed: float = 2.196  # m/s, design speed (Fr 0.26)
    scale: float = 31.599

    @property
    def mass(self):
        """Displaced mass in kg."""
        return WATER_DENSITY * self.displacement


KCS_MODEL = Ship()
