"""The exported planner's clearance projection in torch (``PlannerFromMap``, run eagerly): the
planner's own deployed plans, whichever clearance level decides. No onnxruntime needed; the
exported graphs through onnxruntime are tests/test_deploy.py's."""

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.deploy.export import DeterministicPlanner, load_pair
from dscrl.planner.policy import _field_and_slope, _sample_at

from deploy_runs import _pool, _projected_run


def _first_clear_level(planner, x0, loc, field, lo, hi):
    """The index of the clearance level the planner's projection keeps (len(levels): the fallback)."""
    for index, level in enumerate(planner.clearance_levels):
        candidate = planner.project_clear(x0, loc, field, lo, hi, level, planner.clearance_iterations)
        points = planner._clearance_points(planner.plan_from_pretanh(x0, candidate))
        if bool(_sample_at(field, points, lo, hi)[..., 0].amin() >= planner.min_clearance):
            return index
    return len(planner.clearance_levels)


def test_projected_planner_graph_gives_the_planners_deployed_plans(tmp_path, monkeypatch):
    """The clearance projection (the widest level, then the narrower ones and the fallback as one
    batch, then smaller batches of the rows that still matter; segment points, early exits) as the
    exported modules run it: the planner's plans,
    whichever level decides. To float rounding, not bit for bit: torch's vectorised tanh/atanh
    round a tensor's tail elements on a scalar path, and how many elements that tail holds
    depends on the CPU (its vector width, the kernels torch picks for it) and on the batch (the
    batched levels against the planner's one level at a time): bit for bit on some hosts, up to
    2e-6 m apart on others (an AVX-512 AMD EPYC)."""
    from dscrl.deploy.export import PlannerFromMap

    open_rows = []  # (rows per start, rows still open) of each smaller batch (PlannerFromMap._fewer_rows)
    fewer_rows = PlannerFromMap._fewer_rows

    def spy(self, state, group, constants, first_outside, levels, rows):
        out = fewer_rows(self, state, group, constants, first_outside, levels, rows)
        open_rows.append((rows, int((~out[0][4]).sum())))  # the rows set aside or held are ended
        return out

    monkeypatch.setattr(PlannerFromMap, "_fewer_rows", spy)
    run = _projected_run(tmp_path / "run")
    cfg, task, _, planner, _ = load_pair(run)
    module = DeterministicPlanner(planner)
    pool = _pool(task, cfg.resolution, maps=6, seed=3)
    generator = torch.Generator().manual_seed(0)
    projected, decided_by = 0, set()
    for m in range(len(pool)):
        for _ in range(4):
            x0 = torch.as_tensor(pool.sample_free_points(torch.tensor([m]), 0.0, generator), dtype=torch.float32)
            args = (pool.mask[m:m + 1].float(), pool.sdf[m:m + 1], pool.extent[m:m + 1].float(), x0)
            td = TensorDict({("map", "mask"): pool.mask[m:m + 1], ("map", "sdf"): pool.sdf[m:m + 1],
                             ("map", "extent"): pool.extent[m:m + 1].float(), "x0": x0}, [1])
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                expected = planner(td)["plan"]
                loc, _ = planner.distribution_params(pool.mask[m:m + 1], args[2], x0, sdf=args[1])
                unprojected = planner.plan_from_pretanh(x0, loc)
                got = module(*args)
                lo, hi = args[2][:, :2], args[2][:, 2:]
                decided_by.add(_first_clear_level(planner, x0, loc, _field_and_slope(args[1], 1, lo, hi), lo, hi))
            torch.testing.assert_close(got, expected, rtol=0.0, atol=1e-5)
            projected += int((expected - unprojected).abs().max() > 1e-6)
    assert projected >= 6  # the projection moved plans, so the comparison covers it
    # and the smaller batches took over open rows: 3, then 2, then the single row
    assert {rows for rows, _ in open_rows} == {3, 2, 1}
    assert sum(1 for rows, still in open_rows if rows == 1 and still == 1) >= 3
    assert any(rows == 2 and still == 2 for rows, still in open_rows)
    # the widest level, a narrower one and the fallback each decided some plan
    assert 0 in decided_by and len(decided_by - {0, len(planner.clearance_levels)}) >= 1
    assert len(planner.clearance_levels) in decided_by
