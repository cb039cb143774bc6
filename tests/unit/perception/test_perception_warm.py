"""The perception warm-up loads every kernel of the default detector (every module of the
package), so the first real sweep loads none."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json
    from numba.core.registry import CPUDispatcher
    import importlib, pkgutil
    import marted.perception, marted.io.pcd
    from marted.perception.warm import warm_up
    from marted.bench.perception_scenes import thesis_scene

    mods = [importlib.import_module(f"marted.perception.{m.name}")
            for m in pkgutil.iter_modules(marted.perception.__path__)]
    kernels = {f"{m.__name__}.{k}": v for m in mods for k, v in vars(m).items() if isinstance(v, CPUDispatcher)}
    scene = thesis_scene("crater", 0.15, 2.5, 1)  # built before the warm-up: the simulator's own kernels
    warm_up(scene.config.perception)
    after_warm = {k: len(v.signatures) for k, v in kernels.items()}
    marted.perception.detect.detect_sweep(scene.sweep, scene.config.perception, scene.region)
    marted.perception.detect.detect(scene.sweep.cloud(), scene.config.perception, scene.sweep.sensor_xyz_m())
    after_use = {k: len(v.signatures) for k, v in kernels.items()}
    print(json.dumps({"warm": after_warm, "use": after_use}))
""")


def test_warm_up_loads_every_kernel_a_sweep_uses() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True, timeout=600)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    # Every kernel a real sweep calls is loaded by the warm-up, with the same argument types
    # (helpers called only from other kernels are compiled into them and have no signature).
    assert sum(1 for n in doc["warm"].values() if n > 0) >= 15
    late = {k: (doc["warm"][k], n) for k, n in doc["use"].items() if n != doc["warm"][k]}
    assert late == {}
