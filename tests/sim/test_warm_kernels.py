"""Every numba kernel the mission calls is loaded before READY: none compiles after it.

A fresh process (so nothing is loaded yet) runs the daemon's warm-up, then a short simulated
mission (zeroing, initial fix, sweeps, plans, legs); the signatures every numba kernel of marted
holds are taken at READY and at the end, and every kernel that compiled (or loaded from its
cache) a new signature after READY is named. A kernel left out of the warm-up makes the first sweep or plan of a mission
pay seconds of compilation on the rover, with the wheels waiting.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
from numba.core.dispatcher import Dispatcher
from marted import clock
from marted.config import load
from marted.simrun import run_mission

def dispatchers():
    # Every numba kernel of marted's modules, with the signatures it has loaded or compiled.
    out = {}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("marted") or name.startswith("marted.sim"):  # the rover, not its simulator
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, Dispatcher):
                out[f"{obj.py_func.__module__}.{obj.py_func.__qualname__}"] = {str(k) for k in obj.overloads}
    return out

at_ready = {}

async def snapshot(daemon, rig):
    at_ready.update(dispatchers())

cfg = load(sys.argv[1]).with_updates(sim={"seed": 3}, mission={"duration_s": 150})
out = clock.run(run_mission(cfg, hook=snapshot), virtual=True)
after = dispatchers()
late = sorted(f"{k}{sorted(v - at_ready.get(k, set()))}" for k, v in after.items() if v - at_ready.get(k, set()))
print(json.dumps({"late": late, "kernels": len(after), "sweeps": out.summary["sweeps"],
                  "plans": out.summary["plans"], "fixes": out.summary["fixes"]}))
"""


@pytest.mark.slow
def test_no_kernel_compiles_after_ready() -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT / "configs" / "sim.toml")],
                          capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    # The mission really exercised the kernels: fixes, sweeps and plans after READY.
    assert report["fixes"] >= 3 and report["sweeps"] >= 2 and report["plans"] >= 2, report
    assert report["kernels"] >= 20, report  # the snapshot sees the kernels at all
    assert report["late"] == [], f"kernels loaded or compiled after READY: {report['late']}"
