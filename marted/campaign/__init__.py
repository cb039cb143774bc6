"""Campaign runner: many seeded missions on local worker processes or on a Ray cluster.

One mission's failure (a crash, a timeout, a lost worker) is recorded with its reason and never
ends the campaign; a lost worker's mission is retried. ``mission`` is what travels to a worker
and back (plain data only), ``engines`` where the missions run, ``runner`` the bookkeeping
(results kept per mission as they arrive, resume, ``campaign.json``), ``progress`` what a person
watching sees.
"""

from marted.campaign.engines import (
    ENGINES,
    MAX_TIMEOUT_S,
    RAY_INSTALL_HINT,
    EngineUnavailable,
    InProcessEngine,
    LocalEngine,
    RayEngine,
    import_ray,
    make_engine,
)
from marted.campaign.mission import RESULT_FILE, STATUSES, MissionResult, MissionSpec, run_one
from marted.campaign.progress import Progress
from marted.campaign.runner import (
    NONDETERMINISTIC_FIELDS,
    Engine,
    OnResult,
    deterministic,
    load_done,
    run_campaign,
    summarize,
)

__all__ = [
    "ENGINES", "MAX_TIMEOUT_S", "NONDETERMINISTIC_FIELDS", "RAY_INSTALL_HINT", "RESULT_FILE", "STATUSES", "Engine",
    "EngineUnavailable", "InProcessEngine", "LocalEngine", "MissionResult", "MissionSpec", "OnResult", "Progress",
    "RayEngine", "deterministic", "import_ray", "load_done", "make_engine", "run_campaign", "run_one", "summarize",
]
