"""Benchmark: reference rendering of one 720x576 frame on a ~1 M-triangle mesh.

Measured in the same run, round-robin (each repeat runs every implementation once, so
load on the shared machine falls on all of them alike), as medians and as ratios to one
view cast (``SurfaceScene.render_view``, the floor: a reference needs two):

* servct_reg.reference.render_reference with the default visibility ("hybrid": exact
  segments cast only where the other view's depth cannot settle the pixel);
* the same with visibility="exact" (a segment cast for every reference point, the
  hybrid test's oracle);
* the exact computation with trimesh's Embree ray interface (embreex): first hits for
  both views, then, for every reference point, a first-hit cast from the other camera
  compared with the point's distance.

The report also gives the hybrid test's agreement with the exact one on the frame
(occlusion codes, per image; depth and disparity must be byte-identical), the share of
pixels whose segment it cast, and the exact test's agreement with trimesh. Machines are
noisy: read the ratios. The printout is the report docs/rendering.md shows
(``--table FILE`` also writes it there for ``benchmarks/run.py --docs``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from servct_reg import frames
from servct_reg.reference import Occlusion, ReferenceOptions, render_reference
from servct_reg.render import SurfaceScene, pinhole_directions
from servct_reg.stereo import RectifiedStereo


def terrain_mesh(n: int = 708):
    """A deterministic 160x160 mm tissue-like height field (~2 n^2 triangles) with ridges
    that occlude, at 85-125 mm from the camera."""
    x = np.linspace(-80, 80, n)
    X, Y = np.meshgrid(x, x)
    Z = 105 + 8 * np.sin(X / 7) * np.cos(Y / 9) + 4 * np.sin(X / 2.3 + Y / 3.1)
    # a steep-sided fold 14 mm proud of the surface that hides a band from each eye
    step = lambda x: 1 / (1 + np.exp(-x / 0.05))  # noqa: E731
    with np.errstate(over="ignore"):  # exp overflows to inf far from the fold: the step is 0 or 1 there
        Z -= 14 * (step(X - 2) - step(X - 10)) * step(40 - np.abs(Y))
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    i = np.arange(n - 1)
    rows, cols = np.meshgrid(i, i)
    a = (rows * n + cols).ravel()
    b, c = a + 1, a + n
    d = c + 1
    F = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return V, F


def rig() -> RectifiedStereo:
    f, cx, cy, b = 1000.0, 359.5, 287.5, 5.5
    P1 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    P2 = np.array([[f, 0, cx, -b * f], [0, f, cy, 0], [0, 0, 1, 0]])
    return RectifiedStereo.from_matrices(P1, P2, (720, 576))


def reference_trimesh(intersector, cam_from_ct, stereo):
    """Depth L/R, disparity and occlusion codes with trimesh + embreex."""
    w, h = stereo.image_size
    out = {}
    views = {"left": (cam_from_ct, stereo.K1), "right": (stereo.right_from_left @ cam_from_ct, stereo.K2)}
    for side, (cam, K) in views.items():
        ct_from_cam = frames.invert(cam)
        dirs = frames.rotate(ct_from_cam, pinhole_directions(K, (w, h))).reshape(-1, 3)
        origins = np.broadcast_to(ct_from_cam[:3, 3], dirs.shape)
        tri, ray, loc = intersector.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
        depth = np.full(w * h, np.nan)
        depth[ray] = frames.apply(cam, loc)[:, 2]
        pts = np.full((w * h, 3), np.nan)
        pts[ray] = loc
        out[side] = (depth.reshape(h, w), pts, ct_from_cam[:3, 3])
    disparity = stereo.depth_to_disparity(out["left"][0])
    codes = {}
    for side, other, sign in (("left", "right", -1), ("right", "left", 1)):
        depth, pts, _ = out[side]
        centre = out[other][2]
        d = stereo.depth_to_disparity(depth)
        cols = np.arange(w)[None, :] + sign * d
        outside = (cols < -0.5) | (cols >= w - 0.5)
        cand = (np.isfinite(depth) & ~outside).ravel()
        target = pts[cand]
        dirs = target - centre
        dist = np.linalg.norm(dirs, axis=1)
        tri, ray, loc = intersector.intersects_id(
            np.broadcast_to(centre, dirs.shape), dirs / dist[:, None], multiple_hits=False, return_locations=True
        )
        first = np.full(len(target), np.inf)
        first[ray] = np.linalg.norm(loc - centre, axis=1)
        hidden = np.zeros(w * h, bool)
        hidden[np.flatnonzero(cand)] = first < dist - 0.01
        c = np.full((h, w), Occlusion.VALID, np.uint8)
        c[hidden.reshape(h, w)] = Occlusion.OCCLUDED
        c[outside] = Occlusion.OUTSIDE
        c[~np.isfinite(depth)] = Occlusion.NO_REFERENCE
        codes[side] = c
    return out["left"][0], out["right"][0], disparity, codes["left"], codes["right"]


def round_robin(fns, repeats, fewer=(), fewer_repeats=3):
    """Run each function once per round, ``repeats`` rounds (those in ``fewer`` only in the
    first ``fewer_repeats``). Returns the median wall-clock and CPU milliseconds of each
    (CPU: this process, all its threads; on a shared machine it counts the work done
    rather than the waiting) and the number of runs."""
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for i in range(repeats):
        for name, fn in fns.items():
            if name in fewer and i >= fewer_repeats:
                continue
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
    median = statistics.median
    return ({n: median(t) for n, t in wall.items()}, {n: median(t) for n, t in cpu.items()},
            {n: len(t) for n, t in wall.items()})


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--grid", type=int, default=708, help="height-field side; 708 gives ~1.0 M triangles")
    parser.add_argument("--table", type=Path, help="also write the report (Markdown) to this file")
    parser.add_argument("--summary", type=Path, help="also write the speed target's row as JSON to this file")
    args = parser.parse_args(argv)

    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    V, F = terrain_mesh(args.grid)
    # Place the camera far from the CT origin, as in a real scan.
    ct_from_cam = frames.rigid(np.eye(3), [-140.0, 85.0, 230.0])
    Vct = frames.apply(ct_from_cam, V)
    stereo = rig()
    cam_from_ct = frames.invert(ct_from_cam)

    t0 = time.perf_counter()
    scene = SurfaceScene(Vct, F)
    build_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    intersector = RayMeshIntersector(trimesh.Trimesh(Vct, F, process=False))
    intersector.intersects_first(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))  # builds the BVH
    build_alt = time.perf_counter() - t0

    exact_options = ReferenceOptions(visibility="exact")
    fns = {
        "cast": lambda: scene.render_view(cam_from_ct, stereo.K1, stereo.image_size),
        "hybrid": lambda: render_reference(scene, cam_from_ct, stereo),
        "exact": lambda: render_reference(scene, cam_from_ct, stereo, exact_options),
        "trimesh": lambda: reference_trimesh(intersector, cam_from_ct, stereo),
    }
    # Warm-up, and the outputs to compare; the hybrid run counts the segments it casts.
    cast_sizes = []
    segment_blocked = scene.segment_blocked
    scene.segment_blocked = lambda o, t, tol: (cast_sizes.append(len(t)), segment_blocked(o, t, tol))[1]
    hybrid = render_reference(scene, cam_from_ct, stereo)
    del scene.segment_blocked
    exact = render_reference(scene, cam_from_ct, stereo, exact_options)
    alt = reference_trimesh(intersector, cam_from_ct, stereo)
    fns["cast"]()
    identical = all(np.array_equal(getattr(hybrid, k), getattr(exact, k), equal_nan=True)
                    for k in ("depth_left", "depth_right", "disparity"))
    if not identical:
        raise SystemExit("bench_render: hybrid and exact depth or disparity differ")
    agree_hybrid = [np.mean(getattr(hybrid, f"occlusion_{s}") == getattr(exact, f"occlusion_{s}")) * 100
                    for s in ("left", "right")]
    differ_hybrid = [int(np.sum(getattr(hybrid, f"occlusion_{s}") != getattr(exact, f"occlusion_{s}")))
                     for s in ("left", "right")]
    n_px = stereo.width * stereo.height
    cast_share = sum(cast_sizes) / (2 * n_px) * 100
    both = np.isfinite(exact.depth_left) & np.isfinite(alt[0])
    depth_diff = np.abs(exact.depth_left[both] - alt[0][both]).max()
    agree_l = np.mean(exact.occlusion_left == alt[3]) * 100
    agree_r = np.mean(exact.occlusion_right == alt[4]) * 100

    med, cpu, runs = round_robin(fns, args.repeats, fewer=("trimesh",), fewer_repeats=max(3, args.repeats // 2))
    ratio = {name: m / med["cast"] for name, m in med.items()}
    cpu_ratio = {name: m / cpu["cast"] for name, m in cpu.items()}

    occluded = np.mean(exact.occlusion_left == Occlusion.OCCLUDED) * 100
    report = "\n".join([
        f"720x576, {len(F):,} triangles ({occluded:.1f} % of left pixels occluded); medians of {runs['cast']} "
        f"round-robin runs ({runs['trimesh']} for trimesh). Scene build, once per mesh: ours "
        f"{build_ours * 1e3:.0f} ms, trimesh+embreex {build_alt * 1e3:.0f} ms.",
        "",
        "| implementation | median ms per frame | x one view cast | median CPU ms | x one view cast (CPU) |",
        "|---|---|---|---|---|",
        *(f"| {label} | {med[name]:.0f} | {ratio[name]:.2f} | {cpu[name]:.0f} | {cpu_ratio[name]:.2f} |"
          for name, label in (("cast", "one Open3D view cast (`render_view`)"),
                              ("hybrid", "`render_reference`, hybrid visibility (default)"),
                              ("exact", "`render_reference`, exact visibility (every segment cast)"),
                              ("trimesh", "trimesh + embreex, exact"))),
        "",
        f"Hybrid against exact on this frame: occlusion codes equal on {agree_hybrid[0]:.4f} % (L), "
        f"{agree_hybrid[1]:.4f} % (R) of the pixels ({differ_hybrid[0]} and {differ_hybrid[1]} differ); depth and "
        f"disparity byte-identical; segments cast for {cast_share:.1f} % of the pixels (exact: every pixel with a "
        f"reference inside the other image). Exact against trimesh: depth max |diff| {depth_diff:.1e} mm, occlusion "
        f"codes equal on {agree_l:.3f} % (L), {agree_r:.3f} % (R).",
        "",
        f"Hybrid {med['exact'] / med['hybrid']:.1f}x faster than exact and "
        f"{med['trimesh'] / med['hybrid']:.1f}x faster than trimesh + embreex, in the same run "
        f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at its end). CPU time counts every "
        f"thread of this process (Embree casts on all cores, the NumPy bookkeeping on one).",
    ])
    print(report)
    if args.table:
        args.table.write_text(report + "\n", encoding="utf-8")
    if args.summary:
        rows = [{"target": "reference render, hybrid visibility (bound: 2.5 view casts)",
                 "measured_s": round(med["hybrid"] / 1e3, 4), "bound_s": round(2.5 * med["cast"] / 1e3, 4),
                 "beside": f"{ratio['hybrid']:.2f} view casts ({med['cast']:.0f} ms each); exact visibility "
                           f"{ratio['exact']:.2f}; codes equal on {min(agree_hybrid):.4f} % against exact"}]
        args.summary.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
