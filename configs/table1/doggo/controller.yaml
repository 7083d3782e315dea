# Table I, Doggo: the goal-conditioned controller every task's pair starts from (it does not depend
# on the task): examples/train_doggo_controller.py with these options (its --help says what each
# does; the others keep the script's defaults). A learned residual over a goal-seeking prior,
# commanding a trot gait; PPO on random subgoal walks whose subgoals and segments keep 0.25 m
# (the robot's 0.2 m footprint + 0.05 m). docs/doggo_controller.md has the design.
options:
  frames: 1000000
  seed: 0
  num_envs: 256
  steps: 64
  goal_clearance: 0.25
  segment_checks: 4
  collision_penalty: 5.0
  threads: 1
