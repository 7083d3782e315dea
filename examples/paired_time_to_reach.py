"""Time to reach of two evaluations over the episodes both succeed on (same held-out maps).

TtR averages over successful episodes only, so the column that succeeds more often also times the
harder episodes the other one fails. Given the per-episode CSVs of two `dscrl eval` runs on the same
maps (same --seed and --episodes), this prints both columns' TtR on their common successes:

    dscrl eval RUN --unaligned --seed 10000 --episodes-out unaligned.csv
    dscrl eval RUN --seed 10000 --episodes-out aligned.csv
    python examples/paired_time_to_reach.py unaligned.csv aligned.csv
"""

import argparse

from dscrl.eval import paired_time_to_reach, read_episode_outcomes

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("first", help="per-episode CSV of the first evaluation (dscrl eval --episodes-out)")
parser.add_argument("second", help="per-episode CSV of the second evaluation, same maps")
args = parser.parse_args()

first, second = read_episode_outcomes(args.first), read_episode_outcomes(args.second)
ttr_first, ttr_second, n = paired_time_to_reach(first, second)
print(f"common successes: {n} of {len(first)} episodes")
print(f"TtR {args.first}: {ttr_first:.3f} s   {args.second}: {ttr_second:.3f} s   difference: {ttr_second - ttr_first:+.3f} s")
