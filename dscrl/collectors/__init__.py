"""dscrl.collectors: plan-then-follow collection on top of torchrl's Collector (section 4-C)."""

from dscrl.collectors.plan_follow import PlanFollowCollector, PlanFollowTransform, RandomSubgoals

__all__ = ["PlanFollowCollector", "PlanFollowTransform", "RandomSubgoals"]
