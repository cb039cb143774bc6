#!/usr/bin/env python3
"""Missions in which every Replanner answer is checked against a fresh Planner (issue 6).

    .venv/bin/python tools/replan_check.py [--seeds 100-109] [--jobs 2] [--json FILE]

Each seed runs one simulated mission (``configs/sim.toml``, virtual time) exactly as the daemon
plans: through its Replanner. Every query is planned a second time from scratch on the same
grid, start and goal; the two must agree on success, tier, cost and reason (or raise the same
error). Prints one JSON document: queries and differences per seed, the first differences in
full. Exit code 0 when no query differs.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any


def _summary(result: Any) -> dict[str, object]:
    if isinstance(result, Exception):
        return {"error": f"{type(result).__name__}: {result}"}
    return {"ok": result.ok, "tier": result.tier, "cost": round(result.cost, 9), "reason": result.reason}


def check_seed(seed: int) -> dict[str, Any]:
    """One mission with seed ``seed``: its queries and the differences found."""
    import structlog

    from marted import clock
    from marted.config import load
    from marted.planning.planner import Planner, PlanningError
    from marted.planning.replan import Replanner
    from marted.simrun import run_mission

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    queries = 0
    differences: list[dict[str, object]] = []
    original = Replanner.plan

    def plan_both(planner: Replanner | Planner, grid: Any, start: Any, goal_xy: Any,
                  goal_yaw_rad: Any) -> Any:
        try:
            if isinstance(planner, Replanner):
                return original(planner, grid, start, goal_xy, goal_yaw_rad)
            return planner.plan(grid, start, goal_xy, goal_yaw_rad)
        except PlanningError as err:
            return err

    def checked(self: Replanner, grid: Any, start: Any, goal_xy: Any, goal_yaw_rad: Any = None) -> Any:
        nonlocal queries
        queries += 1
        replanned = plan_both(self, grid, start, goal_xy, goal_yaw_rad)
        fresh = plan_both(Planner(self.rover, self.planning), grid, start, goal_xy, goal_yaw_rad)
        if _summary(replanned) != _summary(fresh):
            differences.append({"query": queries, "replan": _summary(replanned), "scratch": _summary(fresh)})
        if isinstance(replanned, Exception):
            raise replanned
        return replanned

    config = load("configs/sim.toml").with_updates(sim={"seed": seed})
    Replanner.plan = checked  # type: ignore[method-assign]
    try:
        outcome = clock.run(run_mission(config), virtual=True)
    finally:
        Replanner.plan = original  # type: ignore[method-assign]
    return {"seed": seed, "success": bool(outcome.summary["success"]), "queries": queries,
            "differences": differences}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="100-109", help="first-last (inclusive)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", metavar="FILE", help="also write the document here")
    args = parser.parse_args(argv)
    first, _, last = args.seeds.partition("-")
    seeds = list(range(int(first), int(last or first) + 1))
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        runs = list(pool.map(check_seed, seeds))
    found = [d for r in runs for d in r["differences"]]
    doc = {
        "seeds": seeds,
        "queries": sum(int(r["queries"]) for r in runs),
        "differences": len(found),
        "runs": [{"seed": r["seed"], "success": r["success"], "queries": r["queries"],
                  "differences": len(r["differences"])} for r in runs],
        "first_differences": found[:5],
    }
    text = json.dumps(doc, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0 if doc["differences"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
