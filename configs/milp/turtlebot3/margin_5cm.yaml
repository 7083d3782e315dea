# As radius.yaml, with every obstacle grown 5 cm beyond the robot radius: room for the
# controller's tracking error (the paper tunes the MILP's robustness parameter the same way).
options:
  run: turtlebot3/loop
  horizons: [10, 20, 40, 60, 80, 100]
  sweep_maps: 3
  horizon: 100
  maps: 20
  seed: 10000
  time_limit: 60
  highs_threads: 1
  obstacle_margin: 0.05
