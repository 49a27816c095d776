"""
A parametric KCS-like hull built from the principal particulars.

No hull offsets of unclear licence: the form is analytic and fitted to Table 1 of the paper.

Frame: x forward from amidships (Lpp/2), y to port, z up from the calm waterline (base_link).
Half-breadth ``y(x, z) = b(x) * s(x, z)``:

- waterline half-breadth ``b(x) = B/2 * (1 - |xi|^a)``, ``xi = 2x/Lpp``, with its own exponent fore
  (``a_fore``) and aft (``a_aft``), so the centre of buoyancy sits aft of amidships as in the KCS;
- sections are superellipses ``(y/b)^n + (-z/T)^n = 1`` below the waterline, the exponent
  falling from
  ``n_mid`` amidships (a rounded-bilge, near-rectangular midship section, Cm ~ 0.98) to
  ``n_end`` at the
  ends (V-shaped bow and stern sections): ``n(xi) = n_end + (n_mid - n_end)(1 - |xi|^c)``;
- wall-sided above the waterline up to the deck (depth D), which bounds the GZ curve.

``fit_form`` solves ``a_fore``, ``a_aft`` and ``n_end`` so that displacement, block
coefficient and LCB
match Table 1 of the paper (nabla 1.649 m^3 -> Cb 0.6505; LCG = LCB = 3.532 m from the aft
perpendicular) with a waterplane coefficient near the KCS value (~0.82).
"""

from dataclasses import dataclass, replace
from functools import lru_cache
import math

import numpy as np

from roll_forecaster.sim.ship import KCS_MODEL


def superellipse_area_coefficient(n):
    """Area of the quarter superellipse ``(y/b)^n + (z/T)^n <= 1`` divided by ``b T``."""
    return math.gamma(1.0 + 1.0 / n) ** 2 / math.gamma(1.0 + 2.0 / n)


_N_TABLE = np.geomspace(0.7, 80.0, 400)
_CM_TABLE = np.array([superellipse_area_coefficient(n) for n in _N_TABLE])  # increasing in n


def exponent_for_area_coefficient(sigma):
    """Superellipse exponent n with quarter area coefficient ``sigma`` (0.32 .. 0.995)."""
    return np.interp(np.asarray(sigma, dtype=float), _CM_TABLE, _N_TABLE)


@dataclass(frozen=True)
class HullForm:
    """Parameters of the parametric hull (see the module docstring)."""

    lpp: float = KCS_MODEL.lpp
    beam: float = KCS_MODEL.beam
    draft: float = KCS_MODEL.draft
    depth: float = KCS_MODEL.depth
    cm: float = 0.985  # midship section coefficient of the KCS
    p_fore: float = 2.0  # sectional-area-curve exponents
    p_aft: float = 2.0
    dq: float = 1.4  # waterline exponent = SAC exponent + dq (waterline fuller than the SAC)
    deck_fore: float = 6.0  # deck-line exponents (bow flare, wide stern above the waterline)
    deck_aft: float = 12.0
    transom: float = 0.7  # deck half-breadth at the aft perpendicular / (B/2)
    flare_power: float = 1.0  # side shape between waterline and deck: (z / freeboard)^flare_power

    def _xi(self, x):
        return np.clip(2.0 * np.asarray(x, dtype=float) / self.lpp, -1.0, 1.0)

    def waterline_half_breadth(self, x):
        """b(x), m, zero at the perpendiculars."""
        xi = self._xi(x)
        q = np.where(xi >= 0, self.p_fore, self.p_aft) + self.dq
        return 0.5 * self.beam * np.clip(1.0 - np.abs(xi) ** q, 0.0, None)

    def section_area(self, x):
        """Immersed section area at x (calm water, upright), m^2."""
        xi = self._xi(x)
        p = np.where(xi >= 0, self.p_fore, self.p_aft)
        return self.cm * self.beam * self.draft * np.clip(1.0 - np.abs(xi) ** p, 0.0, None)

    def section_exponent(self, x):
        """Superellipse exponent n(x) that gives the section area at x."""
        b = self.waterline_half_breadth(x)
        area = self.section_area(x)
        with np.errstate(divide='ignore', invalid='ignore'):
            sigma = np.where(b > 1e-9, area / (2.0 * np.maximum(b, 1e-12)
                             * self.draft), self.end_sigma())
        return exponent_for_area_coefficient(np.clip(sigma, _CM_TABLE[0], _CM_TABLE[-1]))

    def end_sigma(self):
        """Limit of the section area coefficient at the perpendiculars (mean of both ends)."""
        return self.cm * 0.5 * (self.p_fore / (self.p_fore + self.dq)
                                + self.p_aft / (self.p_aft + self.dq))

    def deck_half_breadth(self, x):
        """Deck-line half-breadth (at z = D - T), m: flared bow, wide (transom) stern."""
        xi = self._xi(x)
        fore = 1.0 - np.abs(xi) ** self.deck_fore
        aft = 1.0 - (1.0 - self.transom) * np.abs(xi) ** self.deck_aft
        deck = 0.5 * self.beam * np.clip(np.where(xi >= 0, fore, aft), 0.0, None)
        return np.maximum(deck, self.waterline_half_breadth(x))

    def half_breadth(self, x, z):
        """Half-breadth y(x, z) >= 0 for -T <= z <= D - T (zero outside the hull)."""
        x, z = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(z, dtype=float))
        b = self.waterline_half_breadth(x)
        n = self.section_exponent(x)
        zeta = np.clip(-z / self.draft, 0.0, 1.0)
        below = b * np.clip(1.0 - zeta ** n, 0.0, None) ** (1.0 / n)
        freeboard = self.depth - self.draft
        up = np.clip(z / freeboard, 0.0, 1.0) ** self.flare_power
        above = b + (self.deck_half_breadth(x) - b) * up
        y = np.where(z >= 0.0, above, below)
        return np.where((z < -self.draft) | (z > freeboard + 1e-12), 0.0, y)

    def section_polygon(self, x, n_below=40, n_above=12):
        """
        Return the closed section outline at x as (y, z) arrays.

        Counter-clockwise, keel to deck on both sides.

        Below the waterline the superellipse is sampled uniformly in its angle parameter (dense
        at the bilge); above it the flared side runs up to the deck.
        """
        b = float(self.waterline_half_breadth(x))
        n = float(self.section_exponent(x))
        theta = np.linspace(0.0, 0.5 * np.pi, n_below)
        ys = b * np.cos(theta) ** (2.0 / n)  # theta = 0: waterline; pi/2: keel
        zs = -self.draft * np.sin(theta) ** (2.0 / n)
        za = np.linspace(0.0, self.depth - self.draft, n_above)[1:]
        ya = self.half_breadth(x, za)
        # port side from keel up to deck, then starboard side from deck down to keel
        port_y = np.concatenate([ys[::-1], ya])
        port_z = np.concatenate([zs[::-1], za])
        return np.concatenate([port_y, -port_y[::-1]]), np.concatenate([port_z, port_z[::-1]])

    def hydrostatics(self, n_x=801):
        """Upright calm-water hydrostatics, integrated over the length (SI, x from amidships)."""
        x = np.linspace(-self.lpp / 2, self.lpp / 2, n_x)
        area = self.section_area(x)
        b = self.waterline_half_breadth(x)
        n = self.section_exponent(x)
        volume = np.trapezoid(area, x)
        lcb = np.trapezoid(area * x, x) / volume
        zeta = np.linspace(0.0, 1.0, 801)
        y = b[:, None] * np.clip(1.0 - zeta[None, :] ** n[:, None],
                                 0.0, None) ** (1.0 / n[:, None])
        moment = 2.0 * np.trapezoid(y * (-zeta[None, :] * self.draft), zeta * self.draft, axis=1)
        zb = np.trapezoid(moment, x) / volume  # below the waterline: negative
        awp = np.trapezoid(2.0 * b, x)
        xf = np.trapezoid(2.0 * b * x, x) / awp
        it = np.trapezoid(2.0 / 3.0 * b ** 3, x)
        il = np.trapezoid(2.0 * b * (x - xf) ** 2, x)
        return {
            'volume': float(volume), 'lcb': float(lcb), 'kb': float(self.draft + zb),
            'awp': float(awp), 'xf': float(xf), 'it': float(it), 'il': float(il),
            'bm': float(it / volume), 'bml': float(il / volume),
            'cb': float(volume / (self.lpp * self.beam * self.draft)),
            'cw': float(awp / (self.lpp * self.beam)), 'cm': float(self.cm),
            'cp': float(volume / (self.lpp * self.cm * self.beam * self.draft)),
            'lcb_from_aft': float(lcb + self.lpp / 2),
        }


@lru_cache(maxsize=None)
def fit_form(volume=KCS_MODEL.displacement, lcb_from_aft=KCS_MODEL.lcg_from_aft, cw=None):
    """
    Fit a HullForm to the given displacement, LCB and waterplane coefficient.

    Newton iteration on three unknowns (the SAC exponents fore and aft and dq).

    The default waterplane coefficient is the usual estimate for a merchant hull,
    Cw = (1 + 2 Cb) / 3 (about 0.77 for the KCS's Cb of 0.65).
    """
    form = HullForm()
    cb = volume / (form.lpp * form.beam * form.draft)
    cw = (1.0 + 2.0 * cb) / 3.0 if cw is None else cw
    lcb_target = lcb_from_aft - form.lpp / 2
    params = np.array([form.p_fore, form.p_aft, form.dq])

    def residual(p):
        trial = replace(form, p_fore=p[0], p_aft=p[1], dq=p[2])
        h = trial.hydrostatics(n_x=401)
        return np.array([h['volume'] / volume - 1.0, (h['lcb'] - lcb_target) / form.lpp,
                         h['cw'] - cw])

    for _ in range(40):
        r = residual(params)
        if np.max(np.abs(r)) < 1e-9:
            break
        jac = np.empty((3, 3))
        for j in range(3):
            step = np.zeros(3)
            step[j] = 1e-5 * max(1.0, abs(params[j]))
            jac[:, j] = (residual(params + step) - r) / step[j]
        params = np.clip(params - np.linalg.solve(jac, r), 0.3, 50.0)
    if np.max(np.abs(residual(params))) > 1e-6:
        raise RuntimeError(f'hull fit did not converge: residual {residual(params)}')
    return replace(form, p_fore=float(params[0]), p_aft=float(params[1]), dq=float(params[2]))


def kcs_like():
    """Return the fitted KCS-like hull of this package."""
    return fit_form()


def bem_half_mesh(form, n_x=64, n_girth=16):
    """
    Panels of the port half (y >= 0) of the wetted hull, as (vertices [V, 3], quad faces [F, 4]).

    Stations are cosine-spaced along the length (finer at the ends); along the girth, the
    superellipse angle is uniform (finer at the bilge). Normals point out of the hull (into the
    water). The end stations collapse to the stem / stern line (degenerate quads become triangles
    when the mesh is cleaned).
    """
    s = np.linspace(0.0, np.pi, n_x + 1)
    xs = -0.5 * form.lpp * np.cos(s)  # aft (-L/2) to fore (+L/2)
    theta = np.linspace(0.0, 0.5 * np.pi, n_girth + 1)  # waterline to keel
    vertices = []
    for x in xs:
        b = float(form.waterline_half_breadth(x))
        n = float(form.section_exponent(x))
        y = b * np.cos(theta) ** (2.0 / n)
        z = -form.draft * np.sin(theta) ** (2.0 / n)
        y[-1] = 0.0
        vertices.extend(zip(np.full_like(y, x), y, z))
    vertices = np.array(vertices)
    m = n_girth + 1
    faces = []
    for i in range(n_x):
        for j in range(n_girth):
            a, b_, c, d = i * m + j, (i + 1) * m + j, (i + 1) * m + j + 1, i * m + j + 1
            faces.append([a, d, c, b_])
    faces = np.array(faces)
    # orient outward: the normal of a port-side panel at mid-girth amidships must point to +y
    centre = vertices[faces[(n_x // 2) * n_girth + n_girth // 4]]
    normal = np.cross(centre[2] - centre[0], centre[3] - centre[1])
    if normal[1] < 0:
        faces = faces[:, ::-1]
    return vertices, faces
