"""Training throughput (sequences/s) and scene-feature precompute rate (NN queries/s).

Prints, on this machine (CPU, and CUDA when torch sees a GPU):

- nearest-neighbour queries/s against a 50,000-point scene cloud (the default ``scene_points``):
  cKDTree, chunked cdist (the GPU path), and the anchor, a brute-force numpy distance matrix;
  ratio = path / anchor. That cloud is uniform in a box, with queries inside it: easy for a KD-tree;
- the same on REAL studio scene surface clouds with the BPS queries of real sequences (body
  vertices and cylinder points of the initialized motions, far from the surfaces: median ~0.25-0.4
  m): plain cKDTree (the anchor) against the per-cell grid (``features.grid_nn``, the CPU path),
  k = 1 (BPS) and k = 3 (PointNet++ interpolation), ratio in the same run; the grid's one-off
  build per scene is reported apart. Queries come from the synthetic set below, or from a studio
  session with ``--studio W/raw/s000``;
- the full BPS precompute of a synthetic training set (body vertices of the initialized motion,
  cylinder points, KD-tree queries): sequences/s and queries/s;
- training sequences/s of Ours (BPS), NO-SCENE and GOAL at the paper-sized defaults (d_model 256,
  4 blocks; GOAL's 2048/1024 MNet), batch 32;
- the anchor of the design goal "features never dominate an epoch": BPS precompute time of a
  sequence (done once) against the training time of one epoch over it (done 1800 times).

    .venv/bin/python benchmarks/bench_training.py [--sequences 48] [--epochs 2] [--device cpu|cuda]
        [--studio W/raw/s000] [--nn-only]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from circle_core.features.nn import PointIndex, brute_force_neighbours  # noqa: E402
from circle_core.models.config import DataConfig, OptimConfig, RunConfig  # noqa: E402


def bench_nn(device: str, n_cloud: int = 50_000, n_queries: int = 1723 * 60) -> dict:
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-3, 0, -3], [3, 2.6, 3], (n_cloud, 3)).astype(np.float32)
    queries = rng.uniform([-3, 0, -3], [3, 2.6, 3], (n_queries, 3)).astype(np.float32)
    out = {}
    t = time.perf_counter()
    anchor_q = queries[:2000]
    for s in range(0, len(anchor_q), 200):
        brute_force_neighbours(cloud, anchor_q[s:s + 200], 1)
    out["brute_force_numpy"] = len(anchor_q) / (time.perf_counter() - t)
    index = PointIndex(cloud, method="kdtree")
    t = time.perf_counter()
    index.query(queries, 1)
    out["kdtree_cpu"] = n_queries / (time.perf_counter() - t)
    t = time.perf_counter()
    PointIndex(cloud, method="cdist").query(queries[:20000], 1)
    out["cdist_cpu"] = 20000 / (time.perf_counter() - t)
    if device == "cuda":
        idx = PointIndex(cloud, device="cuda")
        idx.query(queries[:1000], 1)  # warm-up
        torch.cuda.synchronize()
        t = time.perf_counter()
        idx.query(queries, 1)
        torch.cuda.synchronize()
        out["cdist_cuda"] = n_queries / (time.perf_counter() - t)
    return out


def bench_nn_scenes(ts, body, max_queries: int = 200_000) -> dict:
    """Queries/s (CPU seconds, one thread) of plain cKDTree and of the cell grid on each scene of a
    training set, with that scene's real BPS queries."""
    from scipy.spatial import cKDTree

    from circle_core.features.bps import cylinder_basis
    from circle_core.training.dataset import _to_world, scene_cloud, sequence_queries

    cfg = ts.config.bps
    basis = cylinder_basis(cfg.num_cylinder_points, cfg.cylinder_radius_m, cfg.cylinder_height_m,
                           cfg.basis_seed)
    per_scene: dict = {}
    for i in range(len(ts)):
        got = per_scene.setdefault(ts.scenes[i], [])
        if sum(len(q) for q in got) < max_queries:
            verts, cyl = sequence_queries(ts, i, body, basis)
            got.append(_to_world(ts, i, np.concatenate([verts, cyl], axis=1)).reshape(-1, 3))
    out = {}
    for scene, parts in sorted(per_scene.items()):
        queries = np.concatenate(parts)[:max_queries].astype(np.float32)
        cloud, _ = scene_cloud(ts.scenes_dir, scene, ts.config, ts.root.parent)
        row = {"cloud_points": len(cloud), "queries": len(queries)}
        tree = cKDTree(cloud.astype(np.float64))
        grid = PointIndex(cloud, method="grid")
        for k in (1, 3):
            t = time.process_time()
            d_ref, i_ref = tree.query(queries.astype(np.float64), k=k)
            t_tree = time.process_time() - t
            t = time.process_time()
            grid.query(queries[:1], k)                      # the one-off build of this k
            t_build = time.process_time() - t
            t = time.process_time()
            got = grid.query(queries, k)
            t_grid = time.process_time() - t
            same = np.mean(got.indices.reshape(i_ref.shape) == i_ref)
            row[f"k{k}"] = {"kdtree_per_cpu_s": len(queries) / t_tree, "grid_per_cpu_s": len(queries) / t_grid,
                            "ratio": t_tree / t_grid, "grid_build_cpu_s": t_build,
                            "same_neighbours": float(same),
                            "max_distance_diff_m": float(np.abs(got.distances.reshape(d_ref.shape) - d_ref).max())}
            if k == 1:
                row["median_nn_m"] = float(np.median(d_ref))
        out[scene] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=48, help="synthetic reaching sequences")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 on a shared box)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ap.add_argument("--nn-only", action="store_true",
                    help="stop after the nearest-neighbour and BPS precompute figures (no training)")
    ap.add_argument("--studio", type=Path, default=None,
                    help="a studio session (W/raw/<session>) whose real sequences give the scene NN queries")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from circle_core.body import load_body_model
    from circle_core.training.dataset import build_training_set
    from circle_core.training.synthetic import write_synthetic_studio
    from circle_core.training.train import train_model

    device = args.device
    print(f"device {device}" + (f" ({torch.cuda.get_device_name()})" if device == "cuda" else
                                f", {args.threads} CPU thread(s)"))
    results: dict = {"device": device}
    nn = bench_nn(device)
    results["nn_queries_per_s"] = nn
    print("nearest-neighbour queries/s (50k-point cloud):")
    for k, v in nn.items():
        print(f"  {k:18s} {v:12,.0f}   x{v / nn['brute_force_numpy']:.1f} vs brute force")

    body = load_body_model("anny")
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp)
        per_scene = max(1, args.sequences // 2)
        raw = write_synthetic_studio(ws, ("kitchen", "living_room"), clips_per_scene=per_scene, body=body,
                                     left_hand_every=0)
        data = DataConfig()
        t = time.perf_counter()
        ts = build_training_set(raw, data, body=body)
        t_motion = time.perf_counter() - t
        t = time.perf_counter()
        ts.features("bps")
        t_bps = time.perf_counter() - t
        frames = int(ts.arrays["lengths"].sum())
        queries = frames * (699 + data.bps.num_cylinder_points)
        results["precompute"] = {"sequences": len(ts), "frames": frames, "motion_s": t_motion,
                                 "bps_s": t_bps, "bps_sequences_per_s": len(ts) / t_bps,
                                 "bps_queries_per_s": queries / t_bps}
        print(f"training set: {len(ts)} sequences, {frames} frames at 20 FPS; motion + init "
              f"{t_motion:.1f} s; BPS features {t_bps:.1f} s = {len(ts) / t_bps:.1f} sequences/s, "
              f"{queries / t_bps:,.0f} NN queries/s end to end")
        scene_ts = ts if args.studio is None else build_training_set(args.studio, data, body=body,
                                                                     cache_dir=ws / "studio-cache")
        per_scene = bench_nn_scenes(scene_ts, body)
        results["nn_scene_clouds"] = per_scene
        print("nearest-neighbour queries per CPU-second on studio scene surface clouds, real BPS queries "
              f"({'studio ' + str(args.studio) if args.studio else 'synthetic reaches'}), 1 thread:")
        for scene, row in per_scene.items():
            for k in (1, 3):
                r = row[f"k{k}"]
                print(f"  {scene:15s} k={k} median NN {row['median_nn_m']:.2f} m: cKDTree {r['kdtree_per_cpu_s']:10,.0f}"
                      f"  grid {r['grid_per_cpu_s']:11,.0f}  x{r['ratio']:.1f}  (grid build {r['grid_build_cpu_s']:.1f} s;"
                      f" same neighbours {r['same_neighbours']:.5f})")
        if args.nn_only:
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
            return
        all_ids = list(range(len(ts)))
        ts = dataclasses.replace(ts, splits={"bench": {"train": all_ids, "test": []}})
        results["training"] = {}
        for model in ("bps", "no-scene", "goal"):
            cfg = RunConfig(optim=OptimConfig(epochs=args.epochs, batch_size=32, val_fraction=0.0),
                            evaluate_after=False)
            res = train_model(raw, model, "bench", cfg, None, out_dir=ws / "runs" / model, device=device,
                              training_set=ts)
            # the first epoch pays one-off costs (allocator, feature pages): report the last
            rate = res.history[-1]["sequences_per_s"]
            results["training"][model] = {"sequences_per_s": rate,
                                          "epoch_s": res.history[-1]["epoch_s"],
                                          "parameters": int(torch.load(res.checkpoint, weights_only=True)
                                                            ["n_parameters"])}
            print(f"train {model:9s} {rate:8.1f} sequences/s  "
                  f"({results['training'][model]['parameters'] / 1e6:.1f} M parameters, batch 32)")
        per_seq_features = t_bps / len(ts)
        per_seq_epoch = 1.0 / results["training"]["bps"]["sequences_per_s"]
        ratio = per_seq_features / (per_seq_epoch * 1800)
        results["features_vs_training"] = ratio
        print(f"BPS precompute of a sequence (once) = {per_seq_features * 1e3:.1f} ms; one epoch over "
              f"it = {per_seq_epoch * 1e3:.1f} ms; precompute / 1800 epochs = {ratio:.4f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
