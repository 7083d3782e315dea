import math

import pytest
import torch
from tensordict import TensorDict

from dscrl.eval import (EvalResult, episode_outcomes, format_table, paired_time_to_reach, read_episode_outcomes,
                        summarize, write_episode_outcomes)


def _records(robustness, success, collision, steps):
    return TensorDict(
        {
            "robustness": torch.tensor(robustness, dtype=torch.float32),
            "success": torch.tensor(success),
            "collision": torch.tensor(collision),
            "steps": torch.tensor(steps),
        },
        batch_size=[len(steps)],
    )


def test_success_needs_both_satisfied_plan_and_followed_path():
    # satisfied+followed, satisfied+collided, unsatisfied+followed, satisfied+stuck
    records = _records([0.1, 0.2, -0.05, 0.3], [True, False, True, False], [False, True, False, False], [100, 40, 80, 300])
    result = summarize(records, control_period=0.1)
    assert result.episodes == 4
    assert result.success_rate == pytest.approx(0.25)
    assert result.plan_satisfaction == pytest.approx(0.75)
    assert result.follow_rate == pytest.approx(0.5)
    assert result.collision_rate == pytest.approx(0.25)


def test_time_to_reach_counts_successful_episodes_only():
    records = _records([0.1, 0.1, -1.0, 0.1], [True, True, True, False], [False] * 4, [100, 300, 10, 5])
    result = summarize(records, control_period=0.1)
    assert result.time_to_reach == pytest.approx(20.0)  # (10 s + 30 s) / 2; the unsatisfied one is not counted
    assert result.mean_robustness == pytest.approx((0.1 + 0.1 - 1.0 + 0.1) / 4)


def test_no_success_gives_nan_time_and_empty_records_are_refused():
    result = summarize(_records([-0.1], [True], [False], [10]), control_period=0.1)
    assert result.success_rate == 0 and math.isnan(result.time_to_reach)
    with pytest.raises(ValueError, match="no episodes"):
        summarize(_records([], [], [], []), control_period=0.1)


def test_per_episode_outcomes_add_up_to_the_summary_and_pair_on_common_successes():
    records = _records([0.1, 0.2, -0.05, 0.3], [True, False, True, True], [False, True, False, False], [100, 40, 80, 300])
    rows = episode_outcomes(records, control_period=0.1)
    assert [row["success"] for row in rows] == [True, False, False, True]
    assert rows[2] == {"episode": 2, "success": False, "satisfied": False, "followed": True, "collision": False,
                       "robustness": pytest.approx(-0.05), "steps": 80, "time_s": pytest.approx(8.0)}
    result = summarize(records, control_period=0.1)
    won = [row["time_s"] for row in rows if row["success"]]
    assert sum(won) / len(won) == pytest.approx(result.time_to_reach)
    # a second column that also succeeds on episode 1 (a long one) and is faster on the common ones
    other = episode_outcomes(_records([0.1, 0.2, -0.05, 0.3], [True, True, True, True], [False] * 4,
                                      [90, 900, 80, 280]), control_period=0.1)
    assert summarize(_records([0.1, 0.2, -0.05, 0.3], [True, True, True, True], [False] * 4, [90, 900, 80, 280]),
                     0.1).time_to_reach > result.time_to_reach  # its plain TtR is longer ...
    first, second, n = paired_time_to_reach(rows, other)
    assert n == 2 and first == pytest.approx(20.0) and second == pytest.approx(18.5)  # ... and it is faster
    assert math.isnan(paired_time_to_reach(rows[1:3], other[1:3])[0])  # no common success
    with pytest.raises(ValueError, match="same held-out"):
        paired_time_to_reach(rows, other[:3])


def test_episode_files_read_back_as_written_and_other_files_are_refused(tmp_path):
    rows = episode_outcomes(_records([0.1, -0.2], [True, True], [False, False], [30, 50]), control_period=0.1)
    path = tmp_path / "episodes.csv"
    write_episode_outcomes(path, rows)
    back = read_episode_outcomes(path)
    assert [(r["success"], r["time_s"]) for r in back] == [(r["success"], pytest.approx(r["time_s"])) for r in rows]
    (tmp_path / "other.csv").write_text("episode,sr\n0,1\n")
    with pytest.raises(ValueError, match="no column success, time_s"):
        read_episode_outcomes(tmp_path / "other.csv")
    (tmp_path / "empty.csv").write_text("success,time_s\n")
    with pytest.raises(ValueError, match="no episodes"):
        read_episode_outcomes(tmp_path / "empty.csv")


def test_table_has_the_paper_layout():
    result = EvalResult(1000, 0.981, 92.7, 0.05, 0.99, 0.99, 0.01)
    table = format_table({"sequence": {"unaligned": None, "aligned": result}, "loop": {}})
    lines = table.splitlines()
    assert lines[0].startswith("| TurtleBot3 | SR without alignment | SR with alignment | TtR without (s) | TtR with (s)")
    assert lines[2] == "| sequence | - | 98.1% | - | 92.7 | 1000 |"
    assert lines[3] == "| loop | - | - | - | - | 0 |"


def test_samples_to_converge_is_the_first_point_that_stays_within_the_band():
    from dscrl.eval import samples_to_converge

    samples = [10, 20, 30, 40, 50, 60, 70]
    scores = [0.1, 0.5, 0.97, 0.80, 0.96, 0.98, 0.97]  # dips out of the 5% band at 40, back in from 50
    assert samples_to_converge(samples, scores) == 50
    assert samples_to_converge([1, 2], [0.9, 0.9]) == 1
    assert math.isnan(samples_to_converge([], []))


class _StraightPlanner(torch.nn.Module):
    """A stand-in planning policy: five subgoals 5 cm apart along +x from the start."""

    horizon = 5

    def forward(self, td):
        x0 = td["x0"]
        steps = torch.arange(6, dtype=torch.float32).view(1, -1, 1)
        td["plan"] = x0.unsqueeze(1) + steps * torch.tensor([0.05, 0.0])
        td["plan_noise"] = torch.zeros(x0.shape[0], 5, 2)
        td["plan_log_prob"] = torch.zeros(x0.shape[0])
        return td


def test_sampled_controller_actions_are_seeded_and_leave_the_callers_random_state_alone():
    from dscrl.envs.turtlebot import TurtleBotEnv
    from dscrl.eval import run_episodes
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner import make_control_modules

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=3, resolution=112, seed=0)

    def episodes(**kwargs):
        env = TurtleBotEnv(num_envs=6, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                           include_map=False, seed=0)
        torch.manual_seed(0)
        actor, _ = make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec)
        before = torch.get_rng_state()
        records, path = run_episodes(env, _StraightPlanner(), actor, subgoal_budget=4, trajectories=6, **kwargs)
        assert torch.equal(torch.get_rng_state(), before)  # the evaluation drew from its own stream
        return records, path

    _, mean_path = episodes()
    _, again = episodes()
    assert torch.equal(mean_path, again)
    _, sampled = episodes(sample_actions=True, seed=3)
    _, sampled_again = episodes(sample_actions=True, seed=3)
    _, other_seed = episodes(sample_actions=True, seed=4)
    assert torch.equal(sampled, sampled_again)
    assert not torch.equal(sampled, mean_path)
    assert not torch.equal(sampled, other_seed)


def test_sampled_plans_differ_between_robots_that_share_a_start_and_deployed_plans_do_not():
    from dscrl.envs.turtlebot import TurtleBotEnv
    from dscrl.eval import run_episodes
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner import PlanningPolicy, make_control_modules

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=3, resolution=112, seed=0)
    torch.manual_seed(0)
    planner = PlanningPolicy(horizon=6)

    def plans(**kwargs):
        env = TurtleBotEnv(num_envs=6, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                           include_map=False, seed=0, start_groups=3)
        actor, _ = make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec)
        records, _ = run_episodes(env, planner, actor, subgoal_budget=3, **kwargs)
        return records

    deployed, sampled = plans(), plans(sample_plans=True)
    for records in (deployed, sampled):
        assert torch.equal(records["x0"][:3], records["x0"][:1].expand(3, 2))
        assert torch.equal(records["map_index"][3:], records["map_index"][3:4].expand(3))
    assert (deployed["plan"][:3] == deployed["plan"][:1]).all() and not deployed["plan_sampled"].any()
    assert sampled["plan_sampled"].all() and not torch.equal(sampled["plan"][0], sampled["plan"][1])


def test_executed_phi_sits_beside_plan_phi_and_counts_plans_met_but_executions_not():
    records = _records([0.1, 0.2, -0.05, 0.3], [True, False, True, True], [False, True, False, False], [100, 40, 80, 300])
    assert math.isnan(summarize(records, 0.1).execution_satisfaction)  # records without it: not reported
    assert "executed_robustness" not in episode_outcomes(records, 0.1)[0]
    # plan met, execution met / plan met, execution violated (the collision) / plan violated / plan met, execution met
    records["executed_robustness"] = torch.tensor([0.05, -0.1, -0.2, 0.01])
    result = summarize(records, control_period=0.1)
    assert result.execution_satisfaction == pytest.approx(0.5)
    assert result.plan_kept_execution_violated == pytest.approx(0.25)  # episode 1 only; episode 2's plan failed
    assert result.mean_executed_robustness == pytest.approx((0.05 - 0.1 - 0.2 + 0.01) / 4)
    rows = episode_outcomes(records, control_period=0.1)
    assert [row["executed_satisfied"] for row in rows] == [True, False, False, True]
    assert EvalResult(**result.as_dict()) == result  # results.json round trip
    table = format_table({"sequence": {"aligned": result}}).splitlines()
    assert "phi>0 plan / executed with alignment" in table[0] and "plan met, execution not with alignment" in table[0]
    assert table[2].endswith("| 75.0% / 50.0% | 25.0% |")


def test_plans_whose_segments_cross_obstacles_are_counted_with_their_collisions():
    records = _records([0.1, 0.2, -0.05, 0.3], [True, False, False, True], [False, True, True, False], [100, 40, 80, 300])
    assert math.isnan(summarize(records, 0.1).plan_segments_blocked)  # records without it: not reported
    records["segment_clearance"] = torch.tensor([0.02, -0.01, 0.03, -0.04])  # episodes 1 and 3 blocked
    result = summarize(records, 0.1)
    assert result.plan_segments_blocked == pytest.approx(0.5)
    assert result.collision_rate_blocked == pytest.approx(0.5)  # episode 1 collided, 3 did not
    assert result.collision_rate_clear == pytest.approx(0.5)  # episode 2 collided, 0 did not
    records["segment_clearance"] = torch.full((4,), 0.1)
    clear = summarize(records, 0.1)
    assert clear.plan_segments_blocked == 0.0 and math.isnan(clear.collision_rate_blocked)
    assert clear.collision_rate_clear == pytest.approx(0.5) and EvalResult(**clear.as_dict()).episodes == 4


def test_run_episodes_records_the_executed_trajectory_at_the_plans_clock():
    from dscrl.envs.turtlebot import TurtleBotEnv
    from dscrl.eval import run_episodes
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner import make_control_modules

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=3, resolution=112, seed=0)
    env = TurtleBotEnv(num_envs=6, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                       include_map=False, seed=0)
    torch.manual_seed(0)
    actor, _ = make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec)
    seen = []

    def robustness_fn(plan, sdf, extent):  # the distance travelled from g_0 by the last state
        seen.append(plan.shape)
        return (plan[:, -1] - plan[:, 0]).norm(dim=-1)

    records, path = run_episodes(env, _StraightPlanner(), actor, subgoal_budget=15, robustness_fn=robustness_fn,
                                 trajectories=6)
    executed = records["executed"]
    assert executed.shape == (6, 6, 2) and seen[-1] == (6, 6, 2)
    assert torch.equal(executed[:, 0], records["x0"])  # state 0 is the start
    for k in range(6):
        reached = int(records["subgoals_reached"][k])
        final = path[int(records["steps"][k]), k]
        # a reached subgoal's state is within the goal radius of it; the states after the last reached are the end
        near = (executed[k, 1:reached + 1] - records["plan"][k, 1:reached + 1]).norm(dim=-1)
        assert bool((near <= env.goal_radius + 1e-6).all())
        assert torch.allclose(executed[k, reached + 1:], final.expand(5 - reached, 2))
    assert torch.allclose(records["executed_robustness"], (executed[:, -1] - executed[:, 0]).norm(dim=-1))
