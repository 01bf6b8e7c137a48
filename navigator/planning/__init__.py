"""Contact-aware RRT planning on the vessel surface (paper, sections II-III and V).

Public API (imported lazily so `navigator --help` stays fast):
`plan(anatomy, target, start_point=None, start_direction=None, params=PlannerParams(),
backend="fast", tree=None, catheter=None) -> Plan`, `PlannerParams`, `Plan`.
"""

_LAZY = {"plan": "navigator.planning.planner", "PlannerParams": "navigator.planning.planner",
         "PlannerTree": "navigator.planning.planner", "Plan": "navigator.planning.plan",
         "PlanNode": "navigator.planning.plan"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'navigator.planning' has no attribute {name!r}")


__all__ = sorted(_LAZY)
