"""PlanFollowCollector / PlanFollowTransform on a small real TurtleBotEnv."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from dscrl.collectors import PlanFollowCollector, PlanFollowTransform
from dscrl.envs.turtlebot import TurtleBotEnv
from dscrl.maps import LayoutGenerator, MapPool

HORIZON = 5
NUM_ENVS = 4


@pytest.fixture(scope="module")
def pool():
    return MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=4, resolution=112, seed=0)


def make_env(pool):
    return TurtleBotEnv(num_envs=NUM_ENVS, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                        include_map=False, seed=0)


class FixedOffsetPlanner(torch.nn.Module):
    """A stand-in planning policy: subgoal t is x0 + t * offset (the collector only reads its keys)."""

    def __init__(self, offset):
        super().__init__()
        self.offset = torch.tensor(offset)
        self.horizon = HORIZON

    def forward(self, td):
        x0 = td["x0"]
        steps = torch.arange(HORIZON + 1, dtype=torch.float32).view(1, -1, 1)
        td["plan"] = x0.unsqueeze(1) + steps * self.offset
        td["plan_noise"] = torch.zeros(x0.shape[0], HORIZON, 2)
        td["plan_log_prob"] = torch.full((x0.shape[0],), -1.5)
        return td


def zero_action_policy():
    return TensorDictModule(lambda obs: torch.zeros(obs.shape[0], 2), in_keys=["observation"], out_keys=["action"])


def test_subgoals_advance_one_per_step_and_a_finished_plan_scores_minus_its_steps(pool):
    # Every subgoal equals x0: the robot stands on each one, so it advances exactly one per step.
    collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([0.0, 0.0]), zero_action_policy(),
                                    frames_per_batch=NUM_ENVS * 12, total_frames=NUM_ENVS * 12, subgoal_budget=3)
    control, records = next(iter(collector))
    collector.shutdown()
    assert control.batch_size == torch.Size([NUM_ENVS, 12])
    assert collector.frames == NUM_ENVS * 12
    first_episode = control[:, :HORIZON]
    assert (first_episode["subgoal_index"] == torch.arange(1, HORIZON + 1)).all()
    assert first_episode["next", "done"][:, -1].all() and not first_episode["next", "done"][:, :-1].any()
    assert first_episode["next", "terminated"][:, -1].all()
    assert records is not None and records.batch_size[0] >= NUM_ENVS
    assert records["success"].all() and not records["collision"].any()
    assert (records["steps"] == HORIZON).all()
    assert (records["reward_h"] == -HORIZON).all()
    assert torch.equal(records["plan"][:, 0], records["x0"])
    for key in ("plan", "plan_noise", "plan_log_prob", "robustness", ("map", "mask"), ("map", "sdf"), ("map", "extent")):
        assert key in records.keys(True)
    assert records["map", "mask"].shape == (records.batch_size[0], 112, 112)


def test_a_stuck_subgoal_ends_the_episode_after_its_budget_with_a_penalty(pool):
    budget = 7
    # Subgoals 1 m apart: a robot that never moves is stuck on the first one.
    collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([1.0, 0.0]), zero_action_policy(),
                                    frames_per_batch=NUM_ENVS * budget, total_frames=NUM_ENVS * budget,
                                    subgoal_budget=budget)
    control, records = next(iter(collector))
    collector.shutdown()
    done = control["next", "done"].squeeze(-1)
    assert done[:, budget - 1].all() and not done[:, : budget - 1].any()
    assert control["next", "truncated"][:, budget - 1].all()
    assert not control["next", "terminated"].any()
    assert (~records["success"]).all()
    # steps used + the whole budget for each of the HORIZON subgoals never reached
    assert (records["reward_h"] == -(budget + budget * HORIZON)).all()
    assert (records["subgoals_reached"] == 0).all()


def test_the_share_of_the_subgoal_budget_spent_counts_up_and_restarts_on_each_subgoal(pool):
    budget = 7
    collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([1.0, 0.0]), zero_action_policy(),
                                    frames_per_batch=NUM_ENVS * budget, total_frames=NUM_ENVS * budget,
                                    subgoal_budget=budget)
    control, _ = next(iter(collector))
    collector.shutdown()
    spent = torch.arange(budget, dtype=torch.float32) / budget  # the robot never moves: stuck on subgoal 1
    torch.testing.assert_close(control["subgoal_time"].squeeze(-1), spent.expand(NUM_ENVS, -1))
    torch.testing.assert_close(control["next", "subgoal_time"][:, -1].squeeze(-1), torch.ones(NUM_ENVS))
    standing = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([0.0, 0.0]), zero_action_policy(),
                                   frames_per_batch=NUM_ENVS * 4, total_frames=NUM_ENVS * 4, subgoal_budget=3)
    control, _ = next(iter(standing))  # a subgoal reached every step: the clock restarts every step
    standing.shutdown()
    assert (control["next", "subgoal_time"] == 0).all()


def test_the_env_is_fed_the_current_subgoal(pool):
    transform = PlanFollowTransform(FixedOffsetPlanner([0.05, 0.0]), subgoal_budget=50)
    env = TransformedEnv(make_env(pool), transform)
    td = env.reset()
    torch.testing.assert_close(td["goal"], td["position"] + torch.tensor([0.05, 0.0]))
    torch.testing.assert_close(td["goal_obs"], env.base_env.relative_goal(td["goal"]))
    # the subgoal after the current one, in the robot frame
    torch.testing.assert_close(td["next_goal_obs"], env.base_env.relative_goal(td["position"] + torch.tensor([0.1, 0.0])))


def test_the_next_subgoal_repeats_the_last_one_at_the_end_of_the_plan(pool):
    # Every subgoal is x0: the robot advances one per step; at the last subgoal "next" is that one.
    env = TransformedEnv(make_env(pool), PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), subgoal_budget=50))
    td = env.rollout(HORIZON, zero_action_policy(), break_when_any_done=False)
    last = td["next"][:, HORIZON - 2]  # the step whose next subgoal index is HORIZON
    assert (last["subgoal_index"] == HORIZON).all()
    torch.testing.assert_close(last["next_goal_obs"], last["goal_obs"])
    assert "next_goal_obs" in env.observation_spec.keys()


def test_budget_must_be_positive():
    with pytest.raises(ValueError, match="subgoal_budget"):
        PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), subgoal_budget=0)


def test_the_same_collector_drives_the_doggo():
    from dscrl.envs.doggo import DoggoEnv

    pool = MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=2, resolution=64, seed=0)
    env = DoggoEnv(num_envs=2, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                   include_map=False, seed=0)
    policy = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], 12), in_keys=["observation"], out_keys=["action"])
    collector = PlanFollowCollector(env, FixedOffsetPlanner([0.0, 0.0]), policy,
                                    frames_per_batch=2 * HORIZON, total_frames=2 * HORIZON, subgoal_budget=3)
    control, records = next(iter(collector))
    collector.shutdown()
    assert control["observation"].shape == (2, HORIZON, 74)
    assert records["success"].all() and (records["steps"] == HORIZON).all()


def test_an_ended_episode_writes_one_record_even_if_the_robot_is_stepped_on(pool):
    from torchrl.envs.utils import step_mdp

    transform = PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), subgoal_budget=3)
    env = TransformedEnv(make_env(pool), transform)
    td = env.reset()
    policy = zero_action_policy()
    for _ in range(3 * HORIZON):  # no reset: the robots go on stepping after their plan ended
        td = step_mdp(env.step(policy(td)))
    records = transform.pop_records()
    assert records.batch_size[0] == NUM_ENVS
    assert sorted(records["env_index"].tolist()) == list(range(NUM_ENVS))


def test_collision_penalty_is_charged_on_the_collision_step_only(pool):
    full_ahead = TensorDictModule(lambda obs: torch.tensor([[1.0, 0.0]]).expand(obs.shape[0], 2),
                                  in_keys=["observation"], out_keys=["action"])
    batches = {}
    for penalty in (0.0, 2.5):
        collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([0.0, 0.0]), full_ahead,
                                        frames_per_batch=NUM_ENVS * 150, total_frames=NUM_ENVS * 150,
                                        subgoal_budget=200, collision_penalty=penalty)
        batches[penalty] = next(iter(collector))[0]
        collector.shutdown()
    plain, penalised = batches[0.0], batches[2.5]
    collided = plain["next", "collision"]
    assert collided.any()                      # driving straight for 15 s hits a wall or an obstacle
    torch.testing.assert_close(penalised["next", "reward"], plain["next", "reward"] - 2.5 * collided.float())
    with pytest.raises(ValueError, match="collision_penalty"):
        PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), collision_penalty=-1.0)


def test_deployed_plans_are_the_planners_deterministic_ones_and_records_say_so(pool):
    from dscrl.planner import MapEncoder, PlanningPolicy

    torch.manual_seed(0)
    planner = PlanningPolicy(horizon=HORIZON, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    collector = PlanFollowCollector(make_env(pool), planner, zero_action_policy(), frames_per_batch=NUM_ENVS * 4,
                                    total_frames=-1, subgoal_budget=1)
    transform = collector.transform
    batches = iter(collector)
    _, sampled = next(batches)                       # the collector's exploration mode: sampled plans
    assert sampled is not None and sampled["plan_sampled"].all()
    transform.deployed_plans = True
    next(batches)                                    # episodes planned from here on are deterministic
    _, deployed = next(batches)
    collector.shutdown()
    deployed = deployed[~deployed["plan_sampled"]]
    assert deployed.batch_size[0] > 0 and (deployed["plan_noise"] == 0).all()
    with torch.no_grad():
        again = planner.plan(deployed["map", "mask"], deployed["map", "extent"], deployed["x0"])
    torch.testing.assert_close(deployed["plan"], again, atol=1e-5, rtol=0)


def test_a_stuck_penalty_is_charged_on_the_step_that_spends_the_budget(pool):
    budget = 4
    collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([1.0, 0.0]), zero_action_policy(),
                                    frames_per_batch=NUM_ENVS * budget, total_frames=NUM_ENVS * budget,
                                    subgoal_budget=budget, stuck_penalty=0.7)
    control, _ = next(iter(collector))
    collector.shutdown()
    reward = control["next", "reward"].squeeze(-1)     # a robot standing still makes no progress: 0 per step
    torch.testing.assert_close(reward[:, budget - 1], torch.full((NUM_ENVS,), -0.7))
    torch.testing.assert_close(reward[:, : budget - 1], torch.zeros(NUM_ENVS, budget - 1))
    with pytest.raises(ValueError, match="stuck_penalty"):
        PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), stuck_penalty=-1.0)


def test_a_step_penalty_is_charged_on_every_step_beside_the_other_penalties(pool):
    budget = 4
    batches = {}
    for step_penalty in (0.0, 0.03):
        collector = PlanFollowCollector(make_env(pool), FixedOffsetPlanner([1.0, 0.0]), zero_action_policy(),
                                        frames_per_batch=NUM_ENVS * budget, total_frames=NUM_ENVS * budget,
                                        subgoal_budget=budget, stuck_penalty=0.7, step_penalty=step_penalty)
        batches[step_penalty] = next(iter(collector))[0]["next", "reward"]
        collector.shutdown()
    torch.testing.assert_close(batches[0.03], batches[0.0] - 0.03)  # the stuck step pays both
    assert (batches[0.0][:, budget - 1] == -0.7).all()
    with pytest.raises(ValueError, match="step_penalty"):
        PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), step_penalty=-0.1)


def test_proximity_penalty_grows_into_the_band_around_obstacles(pool):
    full_ahead = TensorDictModule(lambda obs: torch.tensor([[1.0, 0.0]]).expand(obs.shape[0], 2),
                                  in_keys=["observation"], out_keys=["action"])
    batches, envs = {}, {}
    for penalty in (0.0, 0.5):
        envs[penalty] = make_env(pool)
        collector = PlanFollowCollector(envs[penalty], FixedOffsetPlanner([0.0, 0.0]), full_ahead,
                                        frames_per_batch=NUM_ENVS * 150, total_frames=NUM_ENVS * 150,
                                        subgoal_budget=200, proximity_penalty=penalty, proximity_range=0.05)
        batches[penalty] = next(iter(collector))[0]
        collector.shutdown()
    plain, penalised = batches[0.0], batches[0.5]
    torch.testing.assert_close(penalised["next", "position"], plain["next", "position"])  # same drive
    charged = plain["next", "reward"] - penalised["next", "reward"]
    env = envs[0.0]
    margin = env.clearance(plain["next", "position"].reshape(-1, 2),
                           plain["map_index"].reshape(-1)).view(charged.shape) - env.robot_radius
    expected = 0.5 * (1.0 - margin / 0.05).clamp(0.0, 1.0)
    torch.testing.assert_close(charged, expected, atol=1e-5, rtol=0)
    assert (charged == 0).any() and (charged == 0.5).any() and ((charged > 0) & (charged < 0.5)).any()
    with pytest.raises(ValueError, match="proximity_range"):
        PlanFollowTransform(FixedOffsetPlanner([0.0, 0.0]), proximity_penalty=1.0, proximity_range=0.0)


def test_random_subgoals_with_segment_checks_keep_clearance_along_each_segment():
    from tensordict import TensorDict

    from dscrl.collectors import RandomSubgoals
    from dscrl.maps import LayoutGenerator, MapPool, SignedDistanceField

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=8, resolution=64, seed=3)
    maps = torch.arange(8).repeat_interleave(16)
    x0 = torch.as_tensor(pool.sample_free_points(maps, 0.15, torch.Generator().manual_seed(0)), dtype=torch.float32)
    td = TensorDict({"x0": x0, "map": {"sdf": pool.sdf[maps], "extent": pool.extent[maps]}}, [len(maps)])
    sdf = SignedDistanceField.from_field(pool.sdf[maps], pool.extent[maps])

    def worst_inner_clearance(checks):
        goals = RandomSubgoals(12, 0.2, clearance=0.12, generator=torch.Generator().manual_seed(1),
                               segment_checks=checks)(td.clone())
        plan = goals["plan"]
        fractions = torch.linspace(0, 1, 17)[1:-1]
        inner = plan[:, :-1, None] + (plan[:, 1:] - plan[:, :-1])[:, :, None] * fractions[:, None]
        return torch.stack([sdf(inner[:, :, k]) for k in range(len(fractions))], -1).amin(-1)

    loose, tight = worst_inner_clearance(1), worst_inner_clearance(8)
    assert (tight < 0.10).float().mean() < (loose < 0.10).float().mean()
    assert (tight < 0.10).float().mean() < 0.01  # a few where no candidate was clear: the most clear one
    with pytest.raises(ValueError, match="segment_checks"):
        RandomSubgoals(4, segment_checks=0)
