# Table I, Doggo, branch: the planner pre-trained on phi alone, the gait controller from
# controller.yaml (dscrl reproduce passes its weights as --control-checkpoint), then aligned with
# eq. 4 as written (score-function term + lambda * phi, PID lambda). Evaluated by dscrl reproduce
# under the paper's deployment and the full one. Fewer alignment iterations than the TurtleBot3's:
# a Doggo step costs ~100x a TurtleBot3 step on the CPU.
run:
  mode: two-stage
  loss: stl
  seed: 0
task:
  robot: doggo
  task: branch
  num_maps: 512
  eval_maps: 200
planner:
  planner_pretrain_steps: 8000    # phi satisfaction on the training maps still rises at 3,000 steps (Branch: 0.32-0.41 over its last 300, rising)
  planner_pretrain_batch: 256
controller:
  doggo_gait: true
  num_envs: 256
  collision_penalty: 5.0
  stuck_penalty: 0.25
alignment:
  iterations: 6
  control_batches: 1
  planner_updates: 1
  planner_batch: 128
  planner_estimator: score
evaluation:
  eval_episodes: 200
