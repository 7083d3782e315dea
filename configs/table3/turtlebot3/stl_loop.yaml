# Table III, TurtleBot3, loop, loss stl: ours: eq. 4 as written (score-function term on r_h + lambda * phi, phi differentiated, PID lambda).
# Trained from scratch (mode colearn: planner and controller from random weights, aligned in
# alternation). dscrl reproduce table3 runs it for seeds 0..4 (--seed), in chunks of iterations;
# after every chunk the run's own evaluation gives the held-out SR under the paper's deployment
# (the plan as the planner gives it), and the run stops once that SR is within 5% of the task's
# Table I figure, or at --max-samples env transitions.
# Same settings for the three losses (stl, rs, rm); only `loss` differs. The values below are the
# recipe's defaults. Tuned for ours on Cover seed 0: planner steps per iteration (8 of 32 plans
# against 2 of 128: the same path against samples), then the phi steps of the stl_phi variant.
# The baselines got that option and lr_planner 1e-3, pid_kp 0.5 (and 512 plans a step for rm),
# each on Cover seed 0 to 2 M samples: none gave a success, so these values stay
# (docs/results.md, Table III).
run:
  mode: colearn
  loss: stl
  seed: 0
task:
  robot: turtlebot3
  task: loop
  num_maps: 1024
  eval_maps: 200
planner:
  lr_planner: 0.003
controller:
  num_envs: 256
  collision_penalty: 2.0
  stuck_penalty: 2.0
alignment:
  iterations: 5
  control_batches: 2
  planner_updates: 2
  planner_batch: 128
  planner_estimator: score
  pid_kp: 1.0
deployment:
  plan_clearance: -1.0
  plan_segments: 0
  plan_preferred_clearance: 0.0
  plan_candidates: 1
  plan_refine_steps: 0
  plan_min_room: 0.0
  collision_monitor: false
  collision_monitor_steer: false
evaluation:
  eval_episodes: 200
  plot_episodes: 0
