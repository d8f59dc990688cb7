"""Peers side by side on the same depth maps: Open3D VoxelBlockGrid (CPU) integration and
mesh extraction, scikit-image marching cubes on anygs2mesh's own volume (dense copy).

Reads the folder written by `examples/peer_bench.rs` and prints ratios. Run through
`scripts/bench-peers.sh`, which builds everything and installs the pinned peers.
"""
import gc
import json
import os
import sys
import time

import numpy as np

# Runs of every timed step; the best is kept (noisy shared machines).
REPEATS = 3


def open3d_vbg(run, d):
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    voxel, trunc, dmax = run["voxel"], run["truncation"], run["depth_max"]
    mult = trunc / voxel
    times = [float("inf")] * len(run["cameras"])
    # The whole sequence three times into a fresh grid, each view's best time kept (as
    # examples/peer_bench.rs times anygs2mesh).
    vbg = None
    for _ in range(REPEATS):
        # One grid at a time: each reserves its block_count up front (GBs).
        del vbg
        gc.collect()
        vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=voxel,
            block_resolution=16,
            block_count=200000,
            device=dev,
        )
        for i, c in enumerate(run["cameras"]):
            depth = np.load(f"{d}/depth_{i:03d}.npy")
            color = np.load(f"{d}/color_{i:03d}.npy").astype(np.float32)
            # Open3D puts pixel centres at integers; ours are at +0.5.
            K = o3c.Tensor(np.array([[c["fx"], 0, c["cx"] - 0.5], [0, c["fy"], c["cy"] - 0.5], [0, 0, 1]], dtype=np.float64))
            E = o3c.Tensor(np.array(c["world_to_camera"], dtype=np.float64))
            dimg = o3d.t.geometry.Image(o3c.Tensor(depth)).to(dev)
            cimg = o3d.t.geometry.Image(o3c.Tensor(color)).to(dev)
            t = time.perf_counter()
            coords = vbg.compute_unique_block_coordinates(dimg, K, E, 1.0, dmax, mult)
            vbg.integrate(coords, dimg, cimg, K, K, E, 1.0, dmax, mult)
            times[i] = min(times[i], (time.perf_counter() - t) * 1e3)
    ext_ms = float("inf")
    for _ in range(REPEATS):
        t = time.perf_counter()
        mesh = vbg.extract_triangle_mesh(weight_threshold=1.0)
        ext_ms = min(ext_ms, (time.perf_counter() - t) * 1e3)
    legacy = mesh.to_legacy()
    o3d.io.write_triangle_mesh(f"{d}/open3d.ply", legacy)
    return times, ext_ms, len(legacy.triangles)


def skimage_mc(run, d):
    from skimage.measure import marching_cubes

    sdf = np.load(f"{d}/dense_sdf.npy")
    mask = np.load(f"{d}/dense_mask.npy") > 0.5
    v = run["voxel"]
    best = None
    for _ in range(REPEATS):
        t = time.perf_counter()
        verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(v, v, v), mask=mask, method="lewiner")
        ms = (time.perf_counter() - t) * 1e3
        best = ms if best is None else min(best, ms)
    return best, len(faces)


def main():
    d = sys.argv[1]
    run = json.load(open(f"{d}/run.json"))
    ours = run["ours"]
    o3_times, o3_ext, o3_tris = open3d_vbg(run, d)
    o3_med = float(np.median(o3_times))
    print(f"config: {run['views']} views at {run['width']}x{run['height']}, voxel {run['voxel']:.5f}, trunc {run['truncation']:.5f}")
    print(f"integration ms/view (median of each view's best of 3): anygs2mesh {ours['integrate_ms_median']:.1f}  Open3D VBG {o3_med:.1f}  "
          f"-> anygs2mesh is {o3_med / ours['integrate_ms_median']:.2f}x Open3D's throughput")
    if "integrate_nearest_ms_median" in ours:
        nm = ours["integrate_nearest_ms_median"]
        print(f"  like for like (nearest pixel depth, as Open3D): anygs2mesh {nm:.1f} -> {o3_med / nm:.2f}x")
    print(f"full mesh extraction: anygs2mesh {ours['full_mesh_ms']:.0f} ms ({ours['full_mesh_triangles']} tris)  "
          f"Open3D {o3_ext:.0f} ms ({o3_tris} tris)")
    print(f"incremental meshing ms/view (median): anygs2mesh {ours['incremental_mesh_ms_median']:.1f} "
          f"(Open3D has no incremental mode: {o3_ext:.0f} ms per full extraction)")
    out = {"open3d_integrate_ms_median": o3_med, "open3d_integrate_ms": o3_times, "open3d_extract_ms": o3_ext, "open3d_triangles": o3_tris}
    if run.get("dense"):
        sk_ms, sk_tris = skimage_mc(run, d)
        ours_rate = ours["full_mesh_triangles"] / (ours["full_mesh_ms"] / 1e3)
        sk_rate = sk_tris / (sk_ms / 1e3)
        print(f"marching cubes on the same volume: anygs2mesh {ours_rate / 1e6:.2f} M tris/s, scikit-image (lewiner, masked) "
              f"{sk_rate / 1e6:.2f} M tris/s ({sk_tris} tris) -> {ours_rate / sk_rate:.1f}x")
        out.update({"skimage_ms": sk_ms, "skimage_triangles": sk_tris, "ours_mtris_per_s": ours_rate / 1e6, "skimage_mtris_per_s": sk_rate / 1e6})
    json.dump(out, open(f"{d}/peers.json", "w"), indent=1)


def summary(dirs):
    """Best of the rounds (each system's own best per view, per step), ratios from those:
    the rounds alternate the systems, so a noisy period on a shared machine hits both."""
    runs = [json.load(open(f"{d}/run.json")) for d in dirs]
    peers = [json.load(open(f"{d}/peers.json")) for d in dirs]
    ours_view = np.min([r["ours"]["integrate_ms"] for r in runs], axis=0)
    o3_view = np.min([p["open3d_integrate_ms"] for p in peers], axis=0)
    ours_int, o3_int = float(np.median(ours_view)), float(np.median(o3_view))
    r0 = runs[0]
    print(f"best of {len(dirs)} alternating rounds, {r0['views']} views at {r0['width']}x{r0['height']}:")
    print(f"  integration ms/view: anygs2mesh {ours_int:.1f}  Open3D VBG {o3_int:.1f}  -> {o3_int / ours_int:.2f}x Open3D's throughput")
    near_int = None
    if all("integrate_nearest_ms" in r["ours"] for r in runs):
        near_int = float(np.median(np.min([r["ours"]["integrate_nearest_ms"] for r in runs], axis=0)))
        print(f"  like for like, nearest pixel depth as Open3D reads it: anygs2mesh {near_int:.1f}  -> {o3_int / near_int:.2f}x")
    ours_full = min(r["ours"]["full_mesh_ms"] for r in runs)
    o3_ext = min(p["open3d_extract_ms"] for p in peers)
    print(f"  full mesh extraction: anygs2mesh {ours_full:.0f} ms  Open3D {o3_ext:.0f} ms  -> {o3_ext / ours_full:.1f}x")
    out = {"rounds": len(dirs), "ours_integrate_ms_median": ours_int, "open3d_integrate_ms_median": o3_int, "integrate_ratio": o3_int / ours_int,
           "ours_full_mesh_ms": ours_full, "open3d_extract_ms": o3_ext}
    if near_int is not None:
        out.update({"ours_nearest_integrate_ms_median": near_int, "nearest_integrate_ratio": o3_int / near_int})
    if all("skimage_ms" in p for p in peers):
        ours_rate = r0["ours"]["full_mesh_triangles"] / (ours_full / 1e3)
        sk = min(peers, key=lambda p: p["skimage_ms"])
        sk_rate = sk["skimage_triangles"] / (sk["skimage_ms"] / 1e3)
        print(f"  marching cubes: anygs2mesh {ours_rate / 1e6:.2f} M tris/s  scikit-image {sk_rate / 1e6:.2f} M tris/s  -> {ours_rate / sk_rate:.1f}x")
        out.update({"ours_mtris_per_s": ours_rate / 1e6, "skimage_mtris_per_s": sk_rate / 1e6, "mc_ratio": ours_rate / sk_rate})
    json.dump(out, open(f"{os.path.dirname(dirs[0].rstrip('/'))}/summary.json", "w"), indent=1)


if __name__ == "__main__":
    if sys.argv[1] == "summary":
        summary(sys.argv[2:])
    else:
        main()
