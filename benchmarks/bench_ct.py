"""Benchmark: segmentation + marching cubes + decimation of a 512x512x300 CT.

Ours: ``servct_reg.ct.segment`` then ``surface_from_segmentation`` with the
default options (marching cubes on the step-2 grid, vertices moved to the
full-resolution crossings, thin-structure check; pymeshlab cleaning and quadric
decimation to 200 k triangles).
Alternative, measured in the same run: the straightforward route, full-
resolution marching cubes of the same field followed by the same cleaning and
decimation (``step_size=1``).

The volume is generated here (deterministic): an opened torso (rounded box
minus a spherical cavity) with organs (spheres, bowel tori), a 0.6 mm membrane
(thinner than the step-2 grid: ours meshes it at full resolution, the
"hybrid" route), enclosed gas, a 30-degree bevelled endoscope, 0.6 mm blur and
20 HU noise, at 0.7 x 0.7 x 0.8 mm.
Each run is a fresh process (its peak memory is the process's maximum RSS);
the time excludes reading the volume and the accuracy measurement, which is
reported separately. Accuracy: distance from points spread over the final mesh
to the analytic -700 HU iso-surface (mean, 99th percentile) and the mesh's own
distance figures to the full-resolution iso-surface. ``--table FILE`` also writes the
table docs/ct.md shows (for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.special import ndtr

SHAPE = (300, 512, 512)  # z, y, x
SPACING = np.array([0.7, 0.7, 0.8])  # i, j, k
ORIGIN = np.array([-179.0, -179.0, -120.0])
SIGMA, NOISE, AIR, TISSUE, METAL = 0.6, 20.0, -1000.0, 40.0, 3071.0
LEVEL = -700.0


def _rounded_box(p, half, r):
    q = np.abs(p[..., :2]) - (half - r)
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(np.max(q, axis=-1), 0) - r


def _torus(p, centre, R, r):
    q = p - centre
    return np.hypot(np.hypot(q[..., 0], q[..., 1]) - R, q[..., 2]) - r


def _sphere(p, centre, r):
    return np.linalg.norm(p - centre, axis=-1) - r


AXIS = np.array([0.25, -0.9, 0.35]) / np.linalg.norm([0.25, -0.9, 0.35])
TIP = np.array([10.0, -20.0, 5.0])


def tissue_sdf(p):
    """The surface of interest: the opened torso and its organs (gas pockets are filled)."""
    body = _rounded_box(p, np.array([165.0, 115.0]), 60.0)
    cavity = _sphere(p, np.array([0.0, -150.0, 0.0]), 135.0)
    d = np.maximum(body, -cavity)
    organs = [_sphere(p, np.array([-55.0, 15.0, -30.0]), 55.0), _sphere(p, np.array([70.0, 35.0, 60.0]), 32.0),
              _sphere(p, np.array([60.0, 30.0, -70.0]), 30.0),
              _torus(p, np.array([-10.0, 5.0, 70.0]), 38.0, 13.0),
              _torus(p, np.array([25.0, 10.0, 5.0]), 30.0, 11.0)]
    return np.minimum(d, np.minimum.reduce(organs))


def membrane_sdf(p):
    """A 0.6 mm sheet between two organs, about one voxel: the step-2 grid alone would perforate it."""
    n = np.array([0.8, 0.0, 0.6])
    rel = p - np.array([30.0, -5.0, -40.0])
    return np.maximum.reduce([np.abs(rel @ n) - 0.3, np.abs(rel[..., 1]) - 18.0, np.abs(rel @ [0.6, 0.0, -0.8]) - 25.0])


def gas_sdf(p):
    return np.minimum(_sphere(p, np.array([-120.0, 60.0, 20.0]), 9.0), _sphere(p, np.array([110.0, 80.0, -40.0]), 7.0))


def scope_sdf(p, radius=6.0, length=160.0, bevel_deg=30.0):
    back = TIP - length * AXIS
    rel = p - back
    along = rel @ AXIS
    radial = np.linalg.norm(rel - along[..., None] * AXIS, axis=-1) - radius
    tilt = np.cross(AXIS, [0.0, 0.0, 1.0])
    tilt /= np.linalg.norm(tilt)
    n = np.cos(np.radians(bevel_deg)) * AXIS + np.sin(np.radians(bevel_deg)) * tilt
    return np.maximum(np.maximum(radial, (p - TIP) @ n), -along)


def make_volume(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty(SHAPE, np.int16)
    y = ORIGIN[1] + SPACING[1] * np.arange(SHAPE[1])
    x = ORIGIN[0] + SPACING[0] * np.arange(SHAPE[2])
    Y, X = np.meshgrid(y, x, indexing="ij")
    for k0 in range(0, SHAPE[0], 10):
        ks = np.arange(k0, min(k0 + 10, SHAPE[0]))
        z = ORIGIN[2] + SPACING[2] * ks
        p = np.stack(np.broadcast_arrays(X[None], Y[None], z[:, None, None]), -1)
        tissue = np.minimum(np.maximum(tissue_sdf(p), -gas_sdf(p)), membrane_sdf(p))
        v = AIR + (TISSUE - AIR) * ndtr(-tissue / SIGMA) + (METAL - AIR) * ndtr(-scope_sdf(p) / SIGMA)
        v += rng.normal(0.0, NOISE, v.shape)
        out[ks] = np.clip(np.rint(v), -1024, 3071)
    return out


def child(variant: str, path: str) -> None:
    import resource

    from servct_reg.ct.io import CTVolume
    from servct_reg.ct.segment import segment
    from servct_reg.ct.surface import SurfaceOptions, surface_from_segmentation

    ct = CTVolume(np.load(path), ORIGIN, SPACING, np.eye(3), "bench")
    t0 = time.perf_counter()
    seg = segment(ct)
    t_seg = time.perf_counter() - t0
    surface = surface_from_segmentation(ct, seg, SurfaceOptions(step_size=2 if variant == "ours" else 1))
    t_surface = surface.seconds["total"] - surface.seconds["measure"]
    # Accuracy against the analytic TRUE surface (the default edge is the half-maximum),
    # away from the scope's margin (not timed).
    pts = _spread(surface.vertices, surface.triangles)
    # (The thin membrane stays on its iso-surface: leave it out of this figure.)
    d = np.abs(tissue_sdf(pts))
    d = d[(scope_sdf(pts) > 5.0) & (membrane_sdf(pts) > 2.0)]
    print(
        json.dumps(
            dict(
                seconds=t_seg + t_surface,
                segmentation=t_seg,
                stages=surface.seconds,
                peak_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                route=surface.route,
                mc_triangles=surface.marching_cubes_triangles,
                triangles=surface.n_triangles,
                membrane_share=float(np.mean(np.abs(membrane_sdf(pts)) < 1.0)),
                true_mean=float(d.mean()),
                true_p99=float(np.percentile(d, 99)),
                fullres_mean=surface.distance_mean_mm,
                fullres_max=surface.distance_max_mm,
            )
        )
    )


def _spread(vertices, triangles, seed=0):
    rng = np.random.default_rng(seed)
    tri = vertices[triangles]
    u = rng.random((len(triangles), 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    return tri[:, 0] + u[:, :1] * (tri[:, 1] - tri[:, 0]) + u[:, 1:] * (tri[:, 2] - tri[:, 0])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--table", type=Path, help="also write the docs' table (Markdown) to this file")
    parser.add_argument("--child", nargs=2, metavar=("VARIANT", "NPY"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(*args.child)
        return 0

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = Path(tmp) / "ct.npy"
        np.save(path, make_volume())
        t_gen = time.perf_counter() - t0
        runs = {"ours": [], "straightforward": []}
        for _ in range(args.repeats):
            for variant in runs:  # interleaved, so load changes hit both alike
                proc = subprocess.run(
                    [sys.executable, __file__, "--child", variant, str(path)], capture_output=True, text=True
                )
                if proc.returncode != 0:
                    sys.stderr.write(proc.stderr)
                    return 1
                runs[variant].append(json.loads(proc.stdout.strip().splitlines()[-1]))

    def med(variant, key):
        return statistics.median(r[key] for r in runs[variant])

    vox = SPACING.min()
    print(f"# CT segmentation + surface, {SHAPE[2]}x{SHAPE[1]}x{SHAPE[0]} voxels of "
          f"{SPACING[0]}x{SPACING[1]}x{SPACING[2]} mm (volume generated in {t_gen:.0f} s), "
          f"medians of {args.repeats} runs")  # fmt: skip
    print("| route | seconds | segmentation s | peak GB | marching-cubes triangles | final | "
          "mean / p99 distance to true surface (mm) | mean / max distance to full-res iso-surface (mm) | "
          "area on the membrane (%) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for variant, label in (("ours", "ours (step-2 grid, refined)"), ("straightforward", "full-resolution MC")):
        r0 = runs[variant][0]
        print(
            f"| {label} [{r0['route']}] | {med(variant, 'seconds'):.1f} | {med(variant, 'segmentation'):.1f} | "
            f"{max(r['peak_gb'] for r in runs[variant]):.2f} | {r0['mc_triangles']:,} | {r0['triangles']:,} | "
            f"{med(variant, 'true_mean'):.3f} / {med(variant, 'true_p99'):.3f} | "
            f"{med(variant, 'fullres_mean'):.3f} / {med(variant, 'fullres_max'):.3f} | "
            f"{100 * med(variant, 'membrane_share'):.2f} |"
        )
    ratio = med("straightforward", "seconds") / med("ours", "seconds")
    print(f"ratio: {ratio:.1f}x faster than full-resolution marching cubes + decimation "
          f"(half a voxel = {0.5 * vox:.2f} mm)")  # fmt: skip
    stages = {k: statistics.median(r["stages"].get(k, 0.0) for r in runs["ours"]) for k in runs["ours"][0]["stages"]}
    print("ours, median seconds by stage: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))
    if args.table:
        args.table.write_text(doc_table(runs, med, ratio), encoding="utf-8")
    return 0


ROUTES = {"hybrid": "hybrid: step-2 grid, full-resolution patches on the membrane and edges",
          "full": "full: the patches would cover too much, all at full resolution"}


def doc_table(runs, med, ratio) -> str:
    """The table of docs/ct.md ("Speed, with the accuracy kept") and the ratio."""
    lines = ["| route | seconds | peak memory | marching-cubes triangles | mean / p99 distance to the true surface |",
             "|---|---|---|---|---|"]
    route = runs["ours"][0]["route"]
    for variant, label in (("ours", f"ours ({ROUTES.get(route, route)})"),
                           ("straightforward", "full-resolution marching cubes + the same decimation")):
        kilo = f"{runs[variant][0]['mc_triangles'] / 1000:,.0f}".replace(",", " ")
        lines.append(f"| {label} | {med(variant, 'seconds'):.1f} | {max(r['peak_gb'] for r in runs[variant]):.2f} GB | "
                     f"{kilo} k | {med(variant, 'true_mean'):.3f} / {med(variant, 'true_p99'):.3f} mm |")
    return "\n".join(lines) + (f"\n\nratio (same run): {ratio:.1f}x faster; medians of {len(runs['ours'])} runs "
                                f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end).\n")


if __name__ == "__main__":
    sys.exit(main())
