"""``marted study``: a parameter study, every grid setting times every seed, with its report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from marted.campaign import MAX_TIMEOUT_S
from marted.commands import add_config_argument, add_engine_arguments, check_range, run_on_engine

NAME = "study"
HELP = "parameter study: missions for every combination of --grid values and --seeds, with a report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser)
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="a config key and its values (repeat for more keys), e.g. planning.turn_penalty_m=1,2,4")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="fixed",
                        help="a config value the same for every mission, e.g. mission.duration_s=120")
    parser.add_argument("--seeds", default=None, metavar="RANGE", help="seeds, e.g. 0-499 or 1,4,9 (default 0-19)")
    parser.add_argument("--study", default=None, metavar="FILE",
                        help="a study TOML (config, seeds, [grid], [set]); flags given as well are added")
    parser.add_argument("--out", default="run/study", metavar="DIR",
                        help="missions.csv, report.{json,png,html} and one directory per mission")
    parser.add_argument("--jobs", type=int, default=2, metavar="N",
                        help="missions side by side: local worker processes, or Ray CPUs when starting Ray here")
    add_engine_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from marted import logsetup
    from marted.campaign import summarize
    from marted.config import load
    from marted.study import (
        StudyError,
        build_specs,
        load_study_file,
        parse_assignment,
        parse_seeds,
        settings,
        write_report,
    )

    try:
        file: dict[str, Any] = {"config": None, "seeds": None, "grid": [], "set": []}
        if args.study:
            file = load_study_file(Path(args.study))
        base = load(args.config or file["config"] or "configs/sim.toml")
        if args.jobs < 1:
            raise StudyError(f"--jobs must be >= 1 (got {args.jobs})")
        check_range(args.timeout_s, "--timeout-s", 0.001, MAX_TIMEOUT_S)
        grid = [parse_assignment(g, base, "--grid", many=True) for g in [*file["grid"], *args.grid]]
        if not grid:
            raise StudyError("nothing to vary: give --grid KEY=V1,V2,... or a --study file with a [grid]")
        fixed = dict(parse_assignment(a, base, "--set", many=False) for a in [*file["set"], *args.fixed])
        fixed_values = {k: v[0] for k, v in fixed.items()}
        seeds = parse_seeds(args.seeds or file["seeds"] or "0-19")
        grid_settings = settings(grid)
    except StudyError as err:
        print(f"marted study: {err}", file=sys.stderr)
        return 2
    level = "warning"  # the progress lines and the report say what a person needs
    logsetup.configure("warning", base.logging.format)
    out = Path(args.out)
    specs = build_specs(base, grid_settings, seeds, fixed_values, out)
    results = run_on_engine("study", args, specs, out, level)
    if results is None:
        return 2
    title = f"marted study: {len(grid_settings)} settings x {len(seeds)} seeds"
    write_report(results, grid, grid_settings, out, title)
    campaign = summarize(results)
    campaign.update(engine=args.engine, settings=len(grid_settings), seeds=len(seeds))
    (out / "campaign.json").write_text(json.dumps(campaign, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({k: campaign[k] for k in ("runs", "settings", "seeds", "success_rate", "failures", "errors")}))
    print(f"marted study: report in {out / 'report.html'}, every mission in {out / 'missions.csv'}", file=sys.stderr)
    # A finished study is a success whatever the missions scored; missions that did not finish are not.
    return 0 if not campaign["errors"] else 1
