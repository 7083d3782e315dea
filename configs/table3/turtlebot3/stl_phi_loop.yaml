# Table III, TurtleBot3, loop, variant stl_phi: ours, eq. 4 as written, plus after every planner phase
# 100 sample-free steps of the planner's pre-training loss (the hinge on phi, PhiPretraining.hinge_step;
# --planner-phi-steps). Not in eq. 4 and not in the paper: its rows stand beside eq. 4's. It costs no
# env samples: phi is a function of the plan and the map alone.
# Every other setting is stl_loop.yaml's (its base); see that file for how dscrl reproduce table3 runs it.
# Tuned on seed 0 of Cover only: 20 steps converged at 4.77 M samples, 100 steps at 1.82 M
# (docs/results.md, Table III); no other value was tried.
base: stl_loop.yaml
alignment:
  planner_phi_steps: 100
