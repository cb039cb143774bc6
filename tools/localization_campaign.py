"""Localization accuracy campaigns of issue 4 against the simulator (too long for the test suite).

    .venv/bin/python tools/localization_campaign.py [--seed N] [--poses 1000] [--json FILE]

Runs the thesis protocol (20 poses x 5 scans) and the random-pose campaign (every heading, the
whole arena; every 5th pose in the start zone, localized also as an initial fix) in the issue's
scene: UTM-30LX noise, 1 m entrance gap, an unmapped pillar near a wall, 2 % dust. Prints one
JSON document with the error percentiles, failures and wrong-candidate counts, and whether the
issue's goals hold (position p95 <= 10 mm, p99.9 <= 25 mm, yaw p99 <= 0.3 deg, no wrong candidate).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from marted.bench.cases_localization import campaign_config, run_campaign, summarize


def _goals(s: dict[str, object]) -> bool:
    pos, yaw = s["position_mm"], s["yaw_deg"]
    assert isinstance(pos, dict) and isinstance(yaw, dict)
    return bool(s["failed"] == 0 and s["wrong_candidate"] == 0 and pos["p95"] <= 10.0
                and pos["p99.9"] <= 25.0 and yaw["p99"] <= 0.3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--poses", type=int, default=1000)
    parser.add_argument("--json", metavar="FILE", help="also write the document here")
    args = parser.parse_args(argv)
    config = campaign_config()
    doc: dict[str, object] = {"seed": args.seed, "scene": {
        "entrance_gap": list(config.sim.entrance_gap),
        "unmapped_boxes": [b.model_dump() for b in config.sim.unmapped_boxes],
        "lidar": config.sim.lidar.model_dump(),
    }}
    ok = True
    for name, poses, scans in (("thesis_20x5", 20, 5), (f"random_{args.poses}", args.poses, 1)):
        s = summarize(run_campaign(config, poses, scans, args.seed))
        s["goals_met"] = _goals(s)
        ok = ok and bool(s["goals_met"])
        doc[name] = s
    text = json.dumps(doc, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
