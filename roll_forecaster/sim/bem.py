"""
Linear potential-flow (BEM) coefficients of the KCS-like hull with capytaine; writes the data file.

Regenerate the shipped file (a few minutes; capytaine is needed by this command only)::

    python -m roll_forecaster.sim.bem --out roll_forecaster/sim/data/kcs_bem.npz

Zero forward speed (a prototype found capytaine's forward-speed radiation gave negative roll
damping), infinite depth, degrees of freedom sway, heave, roll, pitch about the rotation centre
``(x_G, 0, 0)`` (above the centre of gravity, on the calm waterline: ``hydro`` re-references to any
KG). The hull mesh is the port half (xOz symmetry) of ``hull.kcs_like()``; a waterplane lid removes
the irregular frequencies. Stored per frequency ``omega``: added mass and radiation damping
[4, 4], infinite-frequency added mass, wave excitation (Froude-Krylov + diffraction) per unit
incident amplitude for wave directions ``mu`` 0..180 deg (paper convention: 180 = head seas,
90 = from port), and the free-surface elevation at the three gauges of ``ship.GAUGES``: diffracted
wave (per unit incident amplitude) and radiated wave (per unit motion amplitude of each dof).
Complex amplitudes use capytaine's ``exp(-i omega t)`` convention, phases relative to the
incident wave at the origin.
"""

import argparse
import datetime
import hashlib
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

from roll_forecaster import __version__
from roll_forecaster import GAUGES
from roll_forecaster.sim import hull
from roll_forecaster.sim.ship import GRAVITY, KCS_MODEL, WATER_DENSITY

DOFS = ('Sway', 'Heave', 'Roll', 'Pitch')
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'data' / 'kcs_bem.npz'
DEFAULT_OMEGA = (0.3, 11.0, 48)
DEFAULT_HEADINGS = tuple(range(0, 181, 15))
GAUGE_ORDER = ('bow', 'port', 'starboard')


def build_body(n_x, n_girth, lid=True):
    """Build the capytaine FloatingBody of the hull (symmetric half mesh, optional lid)."""
    import capytaine as cpt

    form = hull.kcs_like()
    vertices, faces = hull.bem_half_mesh(form, n_x=n_x, n_girth=n_girth)
    half = cpt.Mesh(vertices=vertices, faces=faces, name='kcs_like_half')
    mesh = cpt.ReflectionSymmetricMesh(half=half, plane='xOz', name='kcs_like')
    lid_mesh = mesh.generate_lid(z=-0.01 * form.draft) if lid else None
    x_g = KCS_MODEL.lcg_from_aft - KCS_MODEL.lpp / 2
    centre = (x_g, 0.0, 0.0)
    body = cpt.FloatingBody(mesh=mesh, lid_mesh=lid_mesh, name='kcs_like',
                            dofs=cpt.rigid_body_dofs(only=list(DOFS), rotation_center=centre),
                            center_of_mass=centre)
    return body, form, centre


def _elevation(solver, points, result):
    return np.asarray(solver.compute_free_surface_elevation(points, result), dtype=complex)


def run(omegas, headings_deg, n_x=64, n_girth=16, progress=True):
    """Solve all problems; return a dict of arrays ready for ``np.savez``."""
    import capytaine as cpt

    cpt.set_logging(level='ERROR')  # mesh-resolution warnings above ~9 rad/s are expected (tail)
    body, form, centre = build_body(n_x, n_girth)
    solver = cpt.BEMSolver()
    points = np.array([GAUGES[g] for g in GAUGE_ORDER], dtype=float)
    n_w, n_h, n_d = len(omegas), len(headings_deg), len(DOFS)
    added = np.zeros((n_w, n_d, n_d))
    damping = np.zeros((n_w, n_d, n_d))
    excitation = np.zeros((n_w, n_h, n_d), dtype=complex)
    froude_krylov = np.zeros((n_w, n_h, n_d), dtype=complex)
    diffracted = np.zeros((n_w, n_h, len(points)), dtype=complex)
    radiated = np.zeros((n_w, n_d, len(points)), dtype=complex)
    started = time.time()
    for i, omega in enumerate(omegas):
        for j, dof in enumerate(DOFS):
            problem = cpt.RadiationProblem(body=body, radiating_dof=dof, omega=omega,
                                           rho=WATER_DENSITY, g=GRAVITY)
            res = solver.solve(problem, keep_details=True)
            for k, other in enumerate(DOFS):
                added[i, k, j] = res.added_mass[other]
                damping[i, k, j] = res.radiation_damping[other]
            radiated[i, j] = _elevation(solver, points, res)
        for h, mu in enumerate(headings_deg):
            beta = np.deg2rad(-mu)  # propagation direction in the ship frame (capytaine's beta)
            problem = cpt.DiffractionProblem(body=body, wave_direction=beta, omega=omega,
                                             rho=WATER_DENSITY, g=GRAVITY)
            res = solver.solve(problem, keep_details=True)
            fk = cpt.bem.airy_waves.froude_krylov_force(res.problem)
            for k, dof in enumerate(DOFS):
                froude_krylov[i, h, k] = fk[dof]
                excitation[i, h, k] = res.forces[dof] + fk[dof]
            diffracted[i, h] = _elevation(solver, points, res)
        if progress:
            elapsed = time.time() - started
            print(f'bem: omega {omega:6.3f} rad/s ({i + 1}/{n_w}), {elapsed:6.0f} s elapsed, '
                  f'~{elapsed / (i + 1) * (n_w - i - 1):5.0f} s left', file=sys.stderr, flush=True)
    added_inf = np.zeros((n_d, n_d))
    for j, dof in enumerate(DOFS):
        res = solver.solve(cpt.RadiationProblem(body=body, radiating_dof=dof, omega=np.inf,
                                                rho=WATER_DENSITY, g=GRAVITY))
        for k, other in enumerate(DOFS):
            added_inf[k, j] = res.added_mass[other]
    mesh = body.mesh
    return {
        'omega': np.asarray(omegas, dtype=float), 'mu_deg': np.asarray(headings_deg, dtype=float),
        'dofs': np.array(DOFS), 'gauges': np.array(GAUGE_ORDER), 'gauge_xy': points,
        'rotation_center': np.asarray(centre), 'added_mass': added, 'damping': damping,
        'added_mass_inf': added_inf, 'excitation': excitation, 'froude_krylov': froude_krylov,
        'diffracted_elevation': diffracted, 'radiated_elevation': radiated,
        'n_panels': np.int64(mesh.nb_faces), 'mesh_volume': np.float64(mesh.volume),
        'wall_seconds': np.float64(time.time() - started),
    }


def main(argv=None):
    """Run the BEM and write the coefficient file plus its provenance JSON next to it."""
    parser = argparse.ArgumentParser(
        description='Compute the BEM coefficients of the KCS-like hull with capytaine.',
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--out', type=pathlib.Path, default=DEFAULT_OUT, help='output .npz')
    parser.add_argument('--omega', type=float, nargs=3, default=DEFAULT_OMEGA,
                        metavar=('MIN', 'MAX', 'N'), help='frequency grid, rad/s (linear)')
    parser.add_argument('--nx', type=int, default=64, help='panels along the length (half hull)')
    parser.add_argument('--ngirth', type=int, default=16,
                        help='panels along the girth (half hull)')
    args = parser.parse_args(argv)
    try:
        import capytaine as cpt
    except ImportError:
        print('bem: error: capytaine is not installed (pip install capytaine==3.0.0)',
              file=sys.stderr)
        return 2
    omegas = np.linspace(args.omega[0], args.omega[1], int(args.omega[2]))
    data = run(omegas, DEFAULT_HEADINGS, n_x=args.nx, n_girth=args.ngirth)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **data)
    form = hull.kcs_like()
    provenance = {
        'file': args.out.name,
        'sha256': hashlib.sha256(args.out.read_bytes()).hexdigest(),
        'generator': f'roll_forecaster.sim.bem {__version__}',
        'command': 'python -m roll_forecaster.sim.bem '
                   + ' '.join(argv if argv is not None else sys.argv[1:]),
        'created_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
        'solver': f'capytaine {cpt.__version__} (BEMSolver defaults: Delhommeau Green function)',
        'python': platform.python_version(), 'machine': platform.machine(),
        'cpu_count': os.cpu_count(), 'wall_seconds': float(data['wall_seconds']),
        'hull': {'form': 'roll_forecaster.sim.hull.kcs_like()', 'parameters': form.__dict__,
                 'hydrostatics': form.hydrostatics()},
        'mesh': {'half_panels_x': args.nx, 'half_panels_girth': args.ngirth, 'symmetry': 'xOz',
                 'panels': int(data['n_panels']), 'volume_m3': float(data['mesh_volume']),
                 'lid': 'waterplane lid at z = -0.01 T (irregular-frequency removal)'},
        'conditions': {'forward_speed': 0.0, 'water_depth': 'infinite', 'rho': WATER_DENSITY,
                       'g': GRAVITY, 'rotation_center': data['rotation_center'].tolist(),
                       'dofs': list(DOFS),
                       'omega_rad_s': [float(omegas[0]), float(omegas[-1]), len(omegas)],
                       'mu_deg': list(DEFAULT_HEADINGS),
                       'convention': 'complex amplitudes exp(-i omega t); '
                                     'mu 180 = head seas, 90 = from port'},
        'gauges': {name: list(GAUGES[name]) for name in GAUGE_ORDER},
    }
    args.out.with_suffix('.json').write_text(json.dumps(provenance, indent=1) + '\n')
    print(f'bem: wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB) and '
          f'{args.out.with_suffix(".json").name} in {data["wall_seconds"]:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
