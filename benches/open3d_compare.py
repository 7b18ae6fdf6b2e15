#!/usr/bin/env python3
"""Ours against the Open3D pipeline a user would write today (issue 3, "Speed").

For each generated case (`mendcell synth`: nominal.stl, six simulated views,
plan.json, truth.json with the true machine_from_nominal), the views are
merged once with `mendcell merge`, and the same merged scan goes through

  ours:   `mendcell repair --nominal nominal.stl --scan merged.ply`
          (clean, sample, align with no guess, extract, realign, extract;
          time = the sum of its stage timings in report.json, no file I/O)
  Open3D: crop + colour filter + radius outliers + largest DBSCAN cluster,
          Poisson-disk samples of the nominal at the scan's spacing,
          FPFH + RANSAC, point-to-plane ICP (Tukey kernel, coarse then fine),
          distances scan -> aligned nominal thresholded and clustered
          (time = the same stages, after the scan is in memory).

Both transforms are scored the same way: the surface error is the mean
distance of 20k nominal surface samples moved by true^-1 * estimate to the
nominal surface (blind to the part's symmetries, as the tests' bar), and the
rotation error is the angle of R_est R_true^T (meaningful only for parts
without rotational symmetry: bracket, wedge).

Usage:
  pip install open3d-cpu numpy
  python3 benches/open3d_compare.py --mendcell target/release/mendcell \
      [--cases die,bracket,wedge,revolved] [--full-frames] [--work DIR] [--json OUT.json]

Prints one line per case and the ratios ours / Open3D.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import open3d as o3d

# The same parameters as config.toml's [clean] defaults.
WORK_MIN_Z_MM = 0.2
WORK_MAX_Z_MM = 400.0
TABLE_CENTRE = np.array([150.0, 150.0])
REACH_RADIUS_MM = 200.0
MIN_RGB_NORM = 0.35
OUTLIER_MIN_NEIGHBOURS = 4


def run(cmd):
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout}{done.stderr}")
    return done.stdout


def matrix(rows):
    m = np.array(rows, dtype=float)
    assert m.shape == (4, 4), m.shape
    return m


def spacing_of(pcd):
    d = np.asarray(pcd.compute_nearest_neighbor_distance())
    return float(np.median(d))


def open3d_pipeline(merged_path, nominal_path):
    """Returns (machine_from_nominal 4x4, seconds by stage, details)."""
    scan = o3d.io.read_point_cloud(merged_path)
    mesh = o3d.io.read_triangle_mesh(nominal_path)
    mesh.compute_triangle_normals()
    t = {}

    t0 = time.perf_counter()
    pts = np.asarray(scan.points)
    rgb = np.asarray(scan.colors)
    r = np.linalg.norm(pts[:, :2] - TABLE_CENTRE, axis=1)
    keep = (pts[:, 2] > WORK_MIN_Z_MM) & (pts[:, 2] < WORK_MAX_Z_MM) & (r <= REACH_RADIUS_MM)
    if len(rgb):
        keep &= np.linalg.norm(rgb, axis=1) / np.sqrt(3.0) >= MIN_RGB_NORM
    part = scan.select_by_index(np.flatnonzero(keep))
    spacing = spacing_of(part)
    part, _ = part.remove_radius_outlier(nb_points=OUTLIER_MIN_NEIGHBOURS, radius=3.0 * spacing)
    labels = np.asarray(part.cluster_dbscan(eps=2.5 * spacing, min_points=1))
    biggest = np.bincount(labels[labels >= 0]).argmax()
    part = part.select_by_index(np.flatnonzero(labels == biggest))
    if not part.has_normals():
        part.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    t["clean"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n = int(np.ceil(mesh.get_surface_area() / spacing**2))
    nominal = mesh.sample_points_poisson_disk(number_of_points=min(n, 400_000), use_triangle_normal=True)
    t["sample"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # Open3D's global registration tutorial: voxel ~ 5% of the part, normals
    # at 2 voxels, FPFH at 5 voxels, RANSAC with edge-length and distance
    # checkers, then ICP.
    extent = np.linalg.norm(np.asarray(nominal.get_max_bound()) - np.asarray(nominal.get_min_bound()))
    voxel = max(extent * 0.03, 3.0 * spacing)
    src = nominal.voxel_down_sample(voxel)
    tgt = part.voxel_down_sample(voxel)
    for pc in (src, tgt):
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    src_f = o3d.pipelines.registration.compute_fpfh_feature(src, param)
    tgt_f = o3d.pipelines.registration.compute_fpfh_feature(tgt, param)
    reg = o3d.pipelines.registration
    ransac = reg.registration_ransac_based_on_feature_matching(
        src, tgt, src_f, tgt_f, True, 1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100_000, 0.999))
    pose = ransac.transformation
    for threshold, kernel in ((2.0 * voxel, 1.0 * voxel), (1.0, 0.9)):
        icp = reg.registration_icp(
            nominal, part, threshold, pose,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel)),
            reg.ICPConvergenceCriteria(max_iteration=50))
        pose = icp.transformation
    t["align"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    posed = o3d.t.geometry.TriangleMesh.from_legacy(mesh).transform(pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(posed)
    q = o3d.core.Tensor(np.asarray(part.points), dtype=o3d.core.Dtype.Float32)
    dist = scene.compute_distance(q).numpy()
    damaged = part.select_by_index(np.flatnonzero(dist > 0.5))
    regions = 0
    if len(damaged.points):
        lab = np.asarray(damaged.cluster_dbscan(eps=2.5 * spacing, min_points=10))
        regions = int(lab.max() + 1) if len(lab) else 0
    t["extract"] = time.perf_counter() - t0
    details = {
        "clean_points": len(part.points), "nominal_samples": len(nominal.points),
        "fitness": icp.fitness, "rms_mm": icp.inlier_rmse, "regions": regions,
        "ransac_fitness": ransac.fitness,
    }
    return pose, t, details


class Scorer:
    """Surface and rotation error of an estimated machine_from_nominal."""

    def __init__(self, nominal_path, machine_from_nominal_true):
        mesh = o3d.io.read_triangle_mesh(nominal_path)
        o3d.utility.random.seed(7)
        self.samples = np.asarray(mesh.sample_points_uniformly(20_000).points)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        self.true = machine_from_nominal_true

    def __call__(self, estimate):
        true_from_est = np.linalg.inv(self.true) @ estimate
        moved = self.samples @ true_from_est[:3, :3].T + true_from_est[:3, 3]
        d = self.scene.compute_distance(o3d.core.Tensor(moved, dtype=o3d.core.Dtype.Float32)).numpy()
        r = estimate[:3, :3] @ self.true[:3, :3].T
        angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))
        return float(d.mean()), float(angle)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mendcell", default="target/release/mendcell")
    ap.add_argument("--cases", default="die,bracket,wedge,revolved")
    ap.add_argument("--full-frames", action="store_true",
                    help="full 2064 x 1544 PhoXi frames (~3.7M raw, ~130-180k cleaned points) instead of 1032 x 772")
    ap.add_argument("--damage", default="cavity")
    ap.add_argument("--work", default=None, help="where to write the cases (default: a temp dir)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    work = args.work or tempfile.mkdtemp(prefix="open3d_compare_")
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    print(f"open3d {o3d.__version__}, {os.cpu_count()} CPUs, cases in {work}")

    rows = []
    for part in args.cases.split(","):
        case = os.path.join(work, part)
        if not os.path.exists(os.path.join(case, "truth.json")):
            run([args.mendcell, "synth", "--part", part, "--damage", args.damage, "--seed", "5", "--out", case]
                + (["--full-frames"] if args.full_frames else []))
        merged = os.path.join(case, "merged.ply")
        t0 = time.perf_counter()
        run([args.mendcell, "merge", "--plan", os.path.join(case, "plan.json"), "--out", merged])
        merge_s = time.perf_counter() - t0
        truth = json.load(open(os.path.join(case, "truth.json")))
        nominal = os.path.join(case, "nominal.stl")
        score = Scorer(nominal, matrix(truth["machine_from_nominal"]))

        out = os.path.join(case, "ours")
        t0 = time.perf_counter()
        run([args.mendcell, "repair", "--nominal", nominal, "--scan", merged, "--out", out])
        ours_wall = time.perf_counter() - t0
        report = json.load(open(os.path.join(out, "report.json")))
        stages = {k: v / 1e3 for k, v in report["timings_ms"].items()}
        ours_s = sum(v for k, v in stages.items() if k in ("clean", "sample", "align", "extract", "realign"))
        ours_err = score(matrix(report["machine_from_nominal"]))

        pose, o3d_stages, details = open3d_pipeline(merged, nominal)
        o3d_s = sum(o3d_stages.values())
        o3d_err = score(pose)
        raw = sum(v["points"] for v in truth["views"])
        row = {
            "part": part, "raw_points": raw, "merge_s": merge_s,
            "ours": {"s": ours_s, "wall_s": ours_wall, "stages_s": stages,
                     "clean_points": report["clean"]["points"],
                     "surface_error_mm": ours_err[0], "rotation_error_deg": ours_err[1],
                     "regions": len(report["damage"]["regions"])},
            "open3d": {"s": o3d_s, "stages_s": o3d_stages, **details,
                       "surface_error_mm": o3d_err[0], "rotation_error_deg": o3d_err[1]},
        }
        rows.append(row)
        print(f"{part:9s} raw {raw:8d} clean {row['ours']['clean_points']:7d}/{details['clean_points']:7d} | "
              f"ours {ours_s:6.2f} s err {ours_err[0]:.4f} mm {ours_err[1]:.3f} deg | "
              f"open3d {o3d_s:6.2f} s err {o3d_err[0]:.4f} mm {o3d_err[1]:.3f} deg | "
              f"time x{ours_s / o3d_s:.3f}", flush=True)
        print("          ours stages " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
              + " | open3d stages " + ", ".join(f"{k} {v:.2f}" for k, v in o3d_stages.items()), flush=True)

    ours_t = sum(r["ours"]["s"] for r in rows)
    o3d_t = sum(r["open3d"]["s"] for r in rows)
    ours_e = np.mean([r["ours"]["surface_error_mm"] for r in rows])
    o3d_e = np.mean([r["open3d"]["surface_error_mm"] for r in rows])
    print(f"total: ours {ours_t:.2f} s, open3d {o3d_t:.2f} s, time ours/open3d = {ours_t / o3d_t:.3f} "
          f"(goal <= 0.25); mean surface error ours {ours_e:.4f} mm, open3d {o3d_e:.4f} mm "
          f"(ratio {ours_e / o3d_e:.3f}, goal <= 1)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cases": rows, "time_ratio": ours_t / o3d_t, "error_ratio": ours_e / o3d_e}, f, indent=2)


if __name__ == "__main__":
    main()
