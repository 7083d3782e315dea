# Table I, TurtleBot3, loop: the planner pre-trained on phi alone, the controller from
# controller.yaml (dscrl reproduce passes its weights as --control-checkpoint), then aligned with
# eq. 4 as written (score-function term + lambda * phi, PID lambda). Evaluated by dscrl reproduce
# under the paper's deployment and the full one.
run:
  mode: two-stage
  loss: stl
  seed: 0
task:
  robot: turtlebot3
  task: loop
  num_maps: 1024
  eval_maps: 200
planner:
  planner_pretrain_steps: 3000    # (a Loop step costs about 1.35 Sequence steps) the recipe's pre-training: phi + the obstacle hinge at subgoals and 3 points per segment, lr decay, EMA
  planner_pretrain_batch: 256
controller:
  num_envs: 256
  collision_penalty: 2.0
  stuck_penalty: 2.0
alignment:
  iterations: 12
  control_batches: 2
  planner_updates: 2
  planner_batch: 128
  planner_estimator: score
evaluation:
  eval_episodes: 200    # the run's own check; dscrl reproduce evaluates each pair on 1,000 maps under both deployments
