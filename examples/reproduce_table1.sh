#!/usr/bin/env bash
# Table I on the TurtleBot3 (paper section 5-B), all five tasks, in three steps per task:
#   1. the phi-only planner (the unaligned planner):   examples/train_planner_stl.py
#   2. the random-goal controller (task independent, trained once): dscrl train --mode unaligned
#   3. two-stage alignment from that pair, evaluated before (w.o.) and after (w.) on 1,000 held-out episodes.
# Usage: bash examples/reproduce_table1.sh [out_dir]   (results in <out_dir>/<task>/results.json and table.md)
# The controller reads the next subgoal and a near-range LiDAR feature (--control-lookahead --control-near-range 0.5);
# alignment charges a stuck subgoal like a collision and trains the controller on the deployed plans (docs/results.md).
# Deployed plans keep 3 points inside every segment clear and 10 cm beyond the robot radius where the map allows
# (the recipe's --plan-segments 3 --plan-preferred-clearance 0.1 defaults since session 5).
# The random goals of the controller's pre-training keep what deployed subgoals keep (robot radius + 1.5 cm, the
# recipe's default since session 6; 4.5 cm before); 6 M transitions (session 6, runs/ctrl6/c7).
# Session 8: the robot runs behind the LiDAR collision monitor (2 cm margin in pre-training, 1 cm after);
# the controller also reads the share of the subgoal's step budget spent (--control-subgoal-time); stuck and
# collision penalties are 2.0 in both stages; deployed plans that fall short of phi's margin, or pass closer
# than it to an obstacle between subgoals, get 200 Adam steps on min(phi, segment clearance)
# (--plan-refine-steps 200 --plan-refine-segments 8). Loop and Cover planners train on 4,096 maps.
# CONTROL_BATCHES=6 gives the controller three times the PPO on planner goals per iteration.
# Session 9: both pairs are then evaluated with plans replanned round passages that leave the robot less than
# 2 cm beyond its radius (dscrl eval --plan-min-room 0.02, WidePassagePlans); the table is those evaluations.
# Session 10: and behind the steering monitor (--collision-monitor-steer on: the admissible command closest to the
# controller's, and a held robot turns toward a heading it can drive on), deploying the best of 8 plans
# (--plan-candidates 8); each evaluation also writes one CSV row per episode (for paired TtR:
# examples/paired_time_to_reach.py).
# Session 12: then 10 more planner-only iterations of alignment (10 updates x 512 plans each, the controller
# frozen) with the pathwise estimator of the r_h gradient (--planner-estimator pathwise: r_h ~ c - a * length(tau),
# fitted on each batch's successful plans; docs/losses.md).
# Session 13: then a final control phase on those plans: 6 control-only iterations (4 PPO batches each, the planner
# frozen, --planner-updates 0) on the deployed plans of the Table I deployment; the table's aligned column is that run.
set -euo pipefail
OUT=${1:-runs/table1}
TASKS=${TASKS:-"sequence cover branch loop signal"}
mkdir -p "$OUT"

if [ ! -f "$OUT/controller/control_random_goals.pt" ]; then
  dscrl train --task sequence --mode unaligned --planner-pretrain-steps 0 --eval-episodes 200 --eval-maps 200 \
    --control-pretrain-frames "${CONTROL_FRAMES:-6000000}" --collision-penalty 2.0 --stuck-penalty 2.0 \
    --collision-monitor --control-subgoal-time \
    --control-lookahead --control-near-range 0.5 --out-dir "$OUT/controller"
fi

for task in $TASKS; do
  if [ ! -f "$OUT/planner_$task/planner_best.pt" ]; then
    maps=$([ "$task" = cover ] || [ "$task" = loop ] && echo 4096 || echo 1024)
    python examples/train_planner_stl.py --task "$task" --threads 1 --time-budget-s 840 --max-steps 100000 \
      --lr-end 0.0003 --train-maps "$maps" --out-dir "$OUT/planner_$task"
  fi
  dscrl train --task "$task" --mode two-stage --loss stl \
    --planner-checkpoint "$OUT/planner_$task/planner_best.pt" \
    --control-checkpoint "$OUT/controller/control_random_goals.pt" \
    --iterations "${ITERATIONS:-12}" --control-batches "${CONTROL_BATCHES:-2}" --planner-updates 2 --planner-batch 128 \
    --control-lookahead --control-near-range 0.5 --control-subgoal-time \
    --collision-penalty 2.0 --stuck-penalty 2.0 --align-on-deployed-plans \
    --collision-monitor --collision-monitor-margin 0.01 --plan-refine-steps 200 --plan-refine-segments 8 \
    --out-dir "$OUT/$task"
done

for task in $TASKS; do
  if [ ! -f "$OUT/${task}_pathwise/results.json" ]; then
    python examples/continue_alignment.py "$OUT/$task" "$OUT/${task}_pathwise" --more-iterations 10 \
      --control-batches 0 --planner-updates 10 --planner-batch 512 --planner-group-size 2 --lr-align 3e-4 \
      --planner-estimator pathwise --collision-monitor-steer on --eval-episodes 100
  fi
  if [ ! -f "$OUT/${task}_final/results.json" ]; then
    python examples/continue_alignment.py "$OUT/${task}_pathwise" "$OUT/${task}_final" --more-iterations 6 \
      --control-batches 4 --planner-updates 0 --plan-min-room 0.02 --plan-candidates 8 --eval-episodes 100
  fi
done

for task in $TASKS; do
  for column in unaligned aligned pathwise final; do
    run="$OUT/$task"; flag=""
    [ "$column" = unaligned ] && flag=--unaligned
    [ "$column" = pathwise ] && run="$OUT/${task}_pathwise"
    [ "$column" = final ] && run="$OUT/${task}_final"
    dscrl eval "$run" $flag --seed 10000 --plan-min-room 0.02 --collision-monitor-steer on --plan-candidates 8 \
      --json-out "$run/eval_deployed_$column.json" --episodes-out "$run/eval_deployed_$column.csv"
  done
done

python - "$OUT" $TASKS <<'PY'
import json, sys
from pathlib import Path
from dscrl.eval import EvalResult, format_table
out, tasks = Path(sys.argv[1]), sys.argv[2:]
rows = {}
for task in tasks:
    # w.o.: the unaligned pair; w.: the final run (alignment, pathwise planner phase, final control phase)
    evaluations = {"unaligned": out / task / "eval_deployed_unaligned.json",
                   "aligned": out / f"{task}_final" / "eval_deployed_final.json"}
    rows[task] = {column: EvalResult(**json.loads(path.read_text())) for column, path in evaluations.items()}
    wall = sum(json.loads((out / name / "results.json").read_text())["wall_clock_s"]
               for name in (task, f"{task}_pathwise", f"{task}_final"))
    frames = json.loads((out / f"{task}_final" / "results.json").read_text())["frames"]
    print(f"{task}: {frames:,} frames, {wall:.0f} s over the three alignment runs")
print(format_table(rows))
PY
