"""
Nonlinear hydrostatic roll restoring of the hull in waves, from exact section integrals.

The hull's sections are integrated exactly (polygon clipping) for heel angle and local water
level, so the roll moment follows the GZ curve in calm water and changes with heave, pitch and the
passing wave profile along the hull (parametric excitation; Froude-Krylov pressure with the Smith
depth attenuation exp(-k T/2)). ``hydro.HullModel`` holds one ``RestoringStrips`` per KG.
"""

import numpy as np

from roll_forecaster.sim.ship import GRAVITY, WATER_DENSITY


class RestoringStrips:
    """
    Hydrostatic roll moment of the hull in waves, from exact section integrals.

    For each of ``n_strips`` stations, tables over heel angle phi and local water level h (m above
    the calm waterline, in earth axes) hold the lateral moment of the immersed section area about
    G, int y dA (m^3 per m), and the immersed area. The roll moment is
    ``rho g sum_s w_s m_s(h_s, phi)``; in calm water at constant displacement (sinkage s0(phi)) it
    equals -rho g nabla GZ(phi).
    """

    def __init__(self, form, z_g, n_strips=31, h_range=(-0.34, 0.30), n_h=69, phi_max_deg=80.0,
                 n_phi=161):
        self.form = form
        self.z_g = z_g
        x = np.linspace(-form.lpp / 2, form.lpp / 2, n_strips)
        self.x = x
        self.weights = np.full(n_strips, x[1] - x[0])
        self.weights[[0, -1]] *= 0.5
        self.h = np.linspace(*h_range, n_h)
        self.phi = np.linspace(0.0, np.deg2rad(phi_max_deg), n_phi)
        moment = np.zeros((n_strips, n_h, n_phi))
        area = np.zeros((n_strips, n_h, n_phi))
        for s, xs in enumerate(x):
            y, z = form.section_polygon(xs)
            area[s], moment[s] = clipped_section_integrals(y, z, z_g, self.h, self.phi)
        self.moment, self.area = moment, area
        self.volume_table = np.einsum('s,shp->hp', self.weights, area)
        volume = self.volume_table[np.argmin(np.abs(self.h)), 0]
        # calm-water sinkage at constant displacement for each heel
        self.sinkage = np.array([np.interp(volume, self.volume_table[:, p], self.h)
                                 for p in range(n_phi)])
        self.upright_volume = float(volume)
        self._dh = self.h[1] - self.h[0]
        self._dphi = self.phi[1] - self.phi[0]
        self._n_phi = n_phi
        self._flat_all = moment.ravel()
        self._row_offsets = np.arange(n_strips) * (n_h * n_phi)
        self._rho_g_w = WATER_DENSITY * GRAVITY * self.weights

    def calm_gz(self, phi):
        """GZ(phi) in calm water at constant displacement (m), from the tables."""
        phi = np.atleast_1d(np.asarray(phi, dtype=float))
        zero = np.zeros(len(self.x))
        return np.array([-self.moment_in_waves(zero, p) for p in phi]) / (
            WATER_DENSITY * GRAVITY * self.upright_volume)

    def moment_at(self, h, phi):
        """Roll moment (N m) for water levels h [S] and heel phi (rad), bilinear in the tables."""
        return self.moment_in_waves(h, phi, sinkage=False)

    def moment_in_waves(self, h, phi, sinkage=True):
        """
        Roll moment (N m) at heel phi for local water levels h [S] (m, + deeper).

        With ``sinkage`` the calm-water sinkage at this heel (constant displacement) is added.
        Bilinear interpolation in the tables (the hot path of the time integration).
        """
        sign = 1.0 if phi >= 0 else -1.0
        p = abs(phi) / self._dphi
        j = int(p)
        if j > len(self.phi) - 2:
            j, p = len(self.phi) - 2, float(len(self.phi) - 1)
        fp = p - j
        if sinkage:
            h = h + ((1.0 - fp) * self.sinkage[j] + fp * self.sinkage[j + 1])
        q = (h - self.h[0]) / self._dh
        np.clip(q, 0.0, len(self.h) - 1.000001, out=q)
        i = q.astype(np.intp)
        fq = q - i
        base = i * self._n_phi + (j + self._row_offsets)
        flat = self._flat_all
        lo = (1.0 - fp) * flat[base] + fp * flat[base + 1]
        hi = (1.0 - fp) * flat[base + self._n_phi] + fp * flat[base + self._n_phi + 1]
        return sign * float(self._rho_g_w @ (lo + fq * (hi - lo)))

    def sinkage_at(self, phi):
        """Calm-water sinkage (m, + deeper) at heel phi for constant displacement."""
        return float(np.interp(abs(phi), self.phi, self.sinkage))


def clipped_section_integrals(y, z, z_g, h, phi):
    """
    Area and int y dA of a closed section polygon (y, z) heeled by phi about (0, z_g), below z = h.

    Vectorised over h [H] and phi [P]: returns two [H, P] arrays. Green's theorem over the parts
    of the edges under water; the closing segments along the waterline contribute terms that
    depend only on the sums over those parts (so no intersection ordering is needed).
    """
    y0, z0 = np.asarray(y, dtype=float), np.asarray(z, dtype=float) - z_g
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    ye = y0[None, :] * c - z0[None, :] * s  # [P, V] earth axes about G
    ze = y0[None, :] * s + z0[None, :] * c + z_g
    ya, za = ye, ze
    yb, zb = np.roll(ye, -1, axis=1), np.roll(ze, -1, axis=1)
    hh = np.asarray(h, dtype=float)[:, None, None]  # [H, 1, 1]
    ina, inb = za[None] < hh, zb[None] < hh
    dz = zb - za
    with np.errstate(divide='ignore', invalid='ignore'):
        tcross = np.where(np.abs(dz)[None] > 1e-15, (hh - za[None]) / dz[None], 0.0)
    tcross = np.clip(tcross, 0.0, 1.0)
    # parameter interval [t0, t1] of each edge under water
    t0 = np.where(ina, 0.0, np.where(inb, tcross, 0.0))
    t1 = np.where(inb, 1.0, np.where(ina, tcross, 0.0))
    p_y0 = ya[None] + t0 * (yb - ya)[None]
    p_z0 = za[None] + t0 * (zb - za)[None]
    p_y1 = ya[None] + t1 * (yb - ya)[None]
    p_z1 = za[None] + t1 * (zb - za)[None]
    dy = p_y1 - p_y0
    # area = -closed_integral z dy ; int y dA = -closed_integral y z dy (exact for straight edges)
    area_edges = -np.sum(0.5 * (p_z0 + p_z1) * dy, axis=2)
    mom_edges = -np.sum(dy * (2 * p_y0 * p_z0 + p_y0 * p_z1
                              + p_y1 * p_z0 + 2 * p_y1 * p_z1) / 6.0, axis=2)
    sum_dy = np.sum(dy, axis=2)
    sum_dy2 = np.sum(0.5 * (p_y1 ** 2 - p_y0 ** 2), axis=2)
    hh2 = hh[:, :, 0]
    area = area_edges + hh2 * sum_dy
    moment = mom_edges + hh2 * sum_dy2
    return area, moment
