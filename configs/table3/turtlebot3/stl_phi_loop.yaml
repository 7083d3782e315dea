# Table III, TurtleBot3, loop, variant stl_phi: ours, eq. 4 as written, plus after every planner phase
# 20 sample-free steps of the planner's pre-training loss (the hinge on phi, PhiPretraining.hinge_step;
# --planner-phi-steps). Not in eq. 4 and not in the paper: its rows stand beside eq. 4's. It costs no
# env samples: phi is a function of the plan and the map alone.
# Every other setting is stl_loop.yaml's; see that file for how dscrl reproduce table3 runs it.
# Tuned on seed 0 of Cover only (runs/table3_tune): 20 steps was the first value tried.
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
  planner_phi_steps: 20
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
