# Fig. 4, TurtleBot3, cover, loss rs: reward shaping, eq. 5 (phi folded into the policy-gradient reward, detached; PID lambda).
# Aligns Table I's unaligned cover pair (dscrl reproduce fig4 passes its planner_phi.pt as
# --planner-checkpoint and the random-goal controller as --control-checkpoint), seeds 0..4; the
# figure plots the held-out SR before alignment and every 4 iterations (eval/success_rate; the SR of the sampled plans
# followed in training, train/success_rate, for runs without it) against env transitions, with Table I's unaligned and aligned SR as dashed lines.
# Same settings for the three losses (stl, rs, rm); only `loss` differs. Tuned per loss, with the
# same grid for each: lr_align in {1e-4, 1e-3} (the planner's step size in alignment; lr_planner is
# its pre-training's, which a two-stage run's alignment does not use) and pid_kp in {0.5, 1.0}
# (lambda's gain, which scales how strongly phi or the shaped reward enters), by `--override
# --lr-align X --pid-kp Y`. At lr_align 1e-4 alignment moves the planner's weights by 0.3-0.4%
# and the controller's by 9-12% (Cover, seeds 0-1): the losses differ by their planner step, so
# lr_align 1e-3 runs too (docs/results.md, Fig. 4). The values below are the recipe's defaults.
run:
  mode: two-stage
  loss: rs
  seed: 0
task:
  robot: turtlebot3
  task: cover
  num_maps: 1024
  eval_maps: 200
controller:
  num_envs: 256
  collision_penalty: 2.0
  stuck_penalty: 2.0
alignment:
  iterations: 20       # 2.1-2.7 M env samples (Table I aligns for 12); 5-10 min of a shared core per run
  control_batches: 2
  planner_updates: 2
  planner_batch: 128
  planner_estimator: score
  lr_align: 0.0001
  pid_kp: 1.0
deployment:            # the paper's (the plan as the planner gives it), as Table I's reference lines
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
  eval_every: 4       # held-out SR every 4 iterations: the figure's curve when every run logs it
  plot_episodes: 0
