"""The localization warm-up loads every kernel, so the first real scan loads none."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[3] / "tools"

SCRIPT = textwrap.dedent(f"""
    import json, math, sys
    sys.path.insert(0, {str(TOOLS)!r})
    from numba.core.registry import CPUDispatcher
    import numpy as np
    import marted.geometry
    import marted.localization.consistency, marted.localization.lines, marted.localization.proposals
    import marted.localization.refine, marted.localization.table
    from marted.config import Config
    from marted.localization import PosePrior
    from marted.localization.warm import warm_up
    import localization_independent as campaign
    import independent_scans as gen

    mods = [marted.geometry, marted.localization.consistency, marted.localization.lines,
            marted.localization.proposals, marted.localization.refine, marted.localization.table]
    kernels = {{f"{{m.__name__}}.{{k}}": v for m in mods for k, v in vars(m).items()
               if isinstance(v, CPUDispatcher)}}
    config = Config().with_updates(arena={{"openings": [{{"wall": "left", "from_m": 3.0, "to_m": 4.0}}]}})
    _scene, (x, y, yaw), ranges, _rng = campaign.scan_for_seed(5)
    localizer = warm_up(config.rover, config.arena, config.localization)
    after_warm = {{k: len(v.signatures) for k, v in kernels.items()}}
    localizer.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=yaw)
    localizer.fix(gen.ANGLES_RAD, ranges, prior=PosePrior(x, y, yaw, 0.1))
    localizer.fix(gen.ANGLES_RAD, ranges, initial=True)
    after_use = {{k: len(v.signatures) for k, v in kernels.items()}}
    print(json.dumps({{"warm": after_warm, "use": after_use}}))
""")


def test_warm_up_loads_every_kernel_a_fix_uses() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True, timeout=600)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    # Every kernel a real fix calls from Python is loaded by the warm-up with the same argument
    # types (helpers called only from other kernels are compiled into them and have no signature).
    assert sum(1 for n in doc["warm"].values() if n > 0) >= 5
    late = {k: (doc["warm"][k], n) for k, n in doc["use"].items() if n != doc["warm"][k]}
    assert late == {}
