# Table III, TurtleBot3, cover, loss rm: reward machine over the task's region order (its progress reward in the policy gradient).
# Trained from scratch (mode colearn: planner and controller from random weights, aligned in
# alternation). dscrl reproduce table3 runs it for seeds 0..4 (--seed), in chunks of iterations;
# after every chunk the run's own evaluation gives the held-out SR under the paper's deployment
# (the plan as the planner gives it), and the run stops once that SR is within 5% of the task's
# Table I figure, or at --max-samples env transitions.
# Same settings for the three losses (stl, rs, rm); only `loss` differs. The values below are the
# recipe's defaults. Tuned for the reward machine on Cover seed 0, one option at a time to 2 M
# samples: 8 planner steps of 32 plans per iteration (ours' tuned option; its planner then drifts
# off the map), lr_planner 1e-3, pid_kp 0.5, 512 plans a step; none gave a held-out success or a
# sampled plan that satisfies phi, so these values stay (docs/results.md, Table III).
run:
  mode: colearn
  loss: rm
  seed: 0
task:
  robot: turtlebot3
  task: cover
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
