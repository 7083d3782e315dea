# dscrl quickstart: a small TurtleBot3 Sequence pair trained end to end (two-stage: the planner on
# phi, the controller on random goals, then alignment), evaluated on 100 held-out maps. Sized to
# finish within 8 minutes on a quiet 2-core machine: the planner's transformer is most of a pre-training step's
# time, so its steps are few and small (the run's deployment projects its plans clear).
run:
  mode: two-stage
  loss: stl
  out_dir: outputs/quickstart
task:
  robot: turtlebot3
  task: sequence
  num_maps: 64
  eval_maps: 100
planner:
  planner_pretrain_steps: 600
  planner_pretrain_batch: 128
controller:
  num_envs: 256
  control_pretrain_frames: 600000
alignment:
  iterations: 3
  control_batches: 2
  planner_updates: 1
evaluation:
  eval_episodes: 100
