"""Benchmark of dscrl.maps.SignedDistanceField: kdtree (eq. 9) versus grid, speed and accuracy.

One million uniformly random queries on a 224 x 224 mask of a ten-obstacle turtlebot3 layout
(circles and rectangles, so the analytic field is exact), forward and forward + backward, for
``method="kdtree"`` (scikit-learn KD-tree over outline pixels) and ``method="grid"`` (bilinear
``grid_sample`` on an exact distance transform). Also the raw scikit-learn ``KDTree.query``
throughput on the same outline as the peer figure, and the error of each method against the
analytic signed distance in pixels.

Target (issue 3): grid throughput >= 50 x kdtree, mean error <= 0.3 px.

Run:  python benchmarks/bench_sdf.py [--queries 1000000] [--repeats 3] [--batch 1]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from timing import best_time  # noqa: E402  (the benchmarks' shared timer)

import argparse

import numpy as np
import torch

from dscrl.maps import LayoutGenerator, SignedDistanceField
from dscrl.maps.sdf import _outline_points
from dscrl.maps.transforms import world_to_pixel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--resolution", type=int, default=224)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    gen = LayoutGenerator.from_preset("turtlebot3", shapes=("circle", "rectangle"))
    layout = gen.sample(np.random.default_rng(0))
    mask = layout.rasterize(args.resolution)
    extent = layout.extent
    cell = (extent[2] - extent[0]) / args.resolution
    rng = np.random.default_rng(1)
    points_np = rng.uniform(extent[:2], extent[2:], size=(args.queries, 2))
    truth = layout.signed_distance(points_np)
    points = torch.from_numpy(points_np).float()

    print(f"mask {mask.shape}, {len(layout.obstacles)} obstacles, {args.queries:,} queries, "
          f"torch threads {torch.get_num_threads()}, device {args.device}")

    # Peer: scikit-learn's KD-tree query alone on the same outline pixels.
    from sklearn.neighbors import KDTree

    obstacle_outline, _ = _outline_points(mask)
    tree = KDTree(obstacle_outline)
    ij = world_to_pixel(points_np, extent, mask.shape)
    t_peer = best_time(lambda: tree.query(ij, k=1), max(1, args.repeats - 1))
    print(f"peer sklearn KDTree.query:           {args.queries / t_peer / 1e6:8.2f} M queries/s")

    results = {}
    for method in ("kdtree", "grid"):
        sdf = SignedDistanceField(mask, extent, method=method).to(args.device)
        p = points.to(args.device)
        sync = torch.cuda.synchronize if p.is_cuda else (lambda: None)

        def forward():
            with torch.no_grad():
                sdf(p)
            sync()

        def forward_backward():
            q = p.clone().requires_grad_(True)
            sdf(q).sum().backward()
            sync()

        reps = max(1, args.repeats - 1) if method == "kdtree" else args.repeats
        t_fwd = best_time(forward, reps)
        t_bwd = best_time(forward_backward, reps)
        with torch.no_grad():
            err = np.abs(sdf(p).double().cpu().numpy() - truth) / cell
        results[method] = (t_fwd, t_bwd, err)
        print(f"{method:6s} forward:                      {args.queries / t_fwd / 1e6:8.2f} M queries/s")
        print(f"{method:6s} forward + backward:           {args.queries / t_bwd / 1e6:8.2f} M queries/s")
        print(f"{method:6s} error vs analytic: mean {err.mean():.3f} px, max {err.max():.3f} px, "
              f"p99 {np.quantile(err, 0.99):.3f} px")

    # Env-style queries: 4096 robots, one point each, on a pool of 64 maps (rows pick their map).
    from dscrl.maps import MapPool

    pool = MapPool.generate(gen, num_maps=64, resolution=args.resolution, seed=0, progress=False).to(args.device)
    robots = 4096
    index = torch.randint(64, (robots,), generator=torch.Generator().manual_seed(0)).to(args.device)
    where = pool.sample_free_points(index, 0.0, torch.Generator().manual_seed(1))
    sync = torch.cuda.synchronize if where.is_cuda else (lambda: None)
    t_indexed = best_time(lambda: (pool.signed_distance(where, index), sync()), args.repeats)
    t_view = best_time(lambda: (pool.sdf_at(index)(where[:, None]), sync()), args.repeats)
    t_copy = best_time(
        lambda: (SignedDistanceField.from_field(pool.sdf[index], pool.extent[index])(where[:, None]), sync()),
        max(1, args.repeats - 1),
    )
    print(f"pool of 64 maps, {robots} robots, one point each: pool.signed_distance {t_indexed * 1e3:.2f} ms, "
          f"pool.sdf_at(index)(points) {t_view * 1e3:.2f} ms, from_field(pool.sdf[index]) (copies {robots} fields) "
          f"{t_copy * 1e3:.0f} ms")

    kd, grid = results["kdtree"], results["grid"]
    print(f"grid / kdtree throughput: forward {kd[0] / grid[0]:.0f}x, forward + backward {kd[1] / grid[1]:.0f}x")
    print(f"grid / sklearn KDTree.query alone: forward {t_peer / grid[0]:.0f}x")
    ok = kd[0] / grid[0] >= 50 and grid[2].mean() <= 0.3
    print(f"target (grid >= 50x kdtree forward, mean error <= 0.3 px): {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
