# The MILP comparison of the paper's section 5-E on the TurtleBot3 (examples/milp_comparison.py;
# `dscrl reproduce milp` runs every file of this folder). stlpy's encoding of the Loop task solved
# by HiGHS: solve time against T beside the planner's latency, then the MILP's paths at T = 100
# tracked by the shipped aligned Loop pair's controller on 20 held-out maps, beside its planner
# under the paper's deployment. Obstacles grown by the robot radius alone.
options:
  run: turtlebot3/loop        # a shipped pair's name or a Loop run folder
  horizons: [10, 20, 40, 60, 80, 100]
  sweep_maps: 3
  horizon: 100                # the paper's T for the tracked paths
  maps: 20                    # the paper's 20 maps
  seed: 10000                 # the held-out maps of Table I
  time_limit: 60              # seconds per MILP
  highs_threads: 1
  obstacle_margin: 0.0
