"""Benchmark of building the LiDAR's per-map range tables (``PolarRangeTable.from_masks``).

The TurtleBot3 env casts its beams by looking them up in a table built once per map pool (72
directions x 224 x 224 cells a map); evaluations on fresh held-out maps spend most of their setup
here. Times the build of ``--maps`` generated ``turtlebot3`` maps serially (``workers=1``, the
reference) and on a thread pool (``workers=N``), checks that the tables are equal, and prints the
ratio.

Run:  python benchmarks/bench_lidar_build.py [--maps 20] [--workers 2] [--repeats 1]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from timing import best_time  # noqa: E402  (the benchmarks' shared timer)

import argparse

import torch

from dscrl.envs.lidar import PolarRangeTable
from dscrl.maps import LayoutGenerator, MapPool


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", type=int, default=20, help="generated turtlebot3 maps (224 x 224)")
    parser.add_argument("--workers", type=int, default=2, help="threads of the pooled build")
    parser.add_argument("--repeats", type=int, default=1, help="timed builds of each kind (best kept)")
    args = parser.parse_args(argv)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=args.maps, resolution=224, seed=3,
                            progress=False)
    masks, extents = torch.as_tensor(pool.mask), torch.as_tensor(pool.extent)

    def build(workers):
        return PolarRangeTable.from_masks(masks, extents, num_angles=72, num_beams=36, max_range=3.5,
                                          resolution=224, workers=workers)

    assert torch.equal(build(1).table, build(args.workers).table), "the pooled tables differ from the serial ones"
    serial = best_time(lambda: build(1), args.repeats)
    pooled = best_time(lambda: build(args.workers), args.repeats)
    print(f"{args.maps} maps: serial {serial:.2f} s ({serial / args.maps * 1e3:.0f} ms a map), "
          f"{args.workers} workers {pooled:.2f} s; ratio {serial / pooled:.2f}x; tables equal")


if __name__ == "__main__":
    main()
