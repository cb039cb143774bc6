"""Every numba kernel the mission calls is loaded before READY: none compiles after it.

A fresh process (so nothing is loaded yet) runs the daemon's warm-up, then a short simulated
mission (zeroing, initial fix, sweeps, plans, legs) with a listener on numba's compile events
installed at READY; every dispatcher that compiles (or loads from its cache) a new signature
after that is named. A kernel left out of the warm-up makes the first sweep or plan of a mission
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
from numba.core import event
from marted import clock
from marted.config import load
from marted.simrun import run_mission

compiled = []

class Listener(event.Listener):
    def on_start(self, ev):
        compiled.append(str(getattr(ev.data.get("dispatcher"), "py_func", ev.data.get("dispatcher"))))
    def on_end(self, ev):
        pass

async def at_ready(daemon, rig):
    event.register("numba:compile", Listener())

cfg = load(sys.argv[1]).with_updates(sim={"seed": 3}, mission={"duration_s": 150})
out = clock.run(run_mission(cfg, hook=at_ready), virtual=True)
print(json.dumps({"compiled": compiled, "sweeps": out.summary["sweeps"], "plans": out.summary["plans"],
                  "fixes": out.summary["fixes"]}))
"""


@pytest.mark.slow
def test_no_kernel_compiles_after_ready() -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT / "configs" / "sim.toml")],
                          capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    # The mission really exercised the kernels: fixes, sweeps and plans after READY.
    assert report["fixes"] >= 3 and report["sweeps"] >= 2 and report["plans"] >= 2, report
    assert report["compiled"] == [], f"kernels compiled after READY: {sorted(set(report['compiled']))}"
