"""The campaign's bookkeeping: hand the missions to an engine, keep each result as it comes back,
resume an interrupted campaign, and sum the results up for ``campaign.json``.

Each result goes to ``<run_dir>/result.json`` (atomically) the moment it arrives, with the
mission's fingerprint, so a resumed campaign skips exactly the missions that finished with the
same config, whichever engine ran them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol, TextIO

from marted.campaign.mission import RESULT_FILE, MissionResult, MissionSpec
from marted.campaign.progress import Progress
from marted.io.atomic import write_atomic

OnResult = Callable[[MissionResult], None]


class Engine(Protocol):
    """Runs missions and calls ``on_result`` exactly once per mission, from the calling thread."""

    def run(self, specs: list[MissionSpec], on_result: OnResult, note: Callable[[str], None]) -> None: ...


def load_done(spec: MissionSpec) -> MissionResult | None:
    """The kept result of the same mission run to its end before (for ``resume``), else None."""
    path = spec.run_dir / RESULT_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        result = MissionResult.from_json(data)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    same = result.key == spec.key and data.get("fingerprint") == spec.fingerprint()
    return result if result.status == "done" and same else None


def run_campaign(specs: Iterable[MissionSpec], engine: Engine, out: Path, resume: bool = False,
                 stream: TextIO | None = None) -> list[MissionResult]:
    """Run every mission (skipping those already done when ``resume``); results in ``specs`` order."""
    specs = list(specs)
    out.mkdir(parents=True, exist_ok=True)
    kept: dict[str, MissionResult] = {}
    if resume:
        for spec in specs:
            done = load_done(spec)
            if done is not None:
                kept[spec.key] = done
    todo = [s for s in specs if s.key not in kept]
    progress = Progress(len(specs), len(kept), out / "campaign.log", stream)
    if resume:
        progress.note(f"resume: {len(kept)} missions already done, {len(todo)} to run")
    results = dict(kept)
    by_key = {s.key: s for s in todo}

    def on_result(result: MissionResult) -> None:
        if result.key in results and result.key not in kept:
            raise RuntimeError(f"mission {result.key} came back twice")  # the runner's own invariant
        results[result.key] = result
        spec = by_key[result.key]
        kept_json = {**result.to_json(), "fingerprint": spec.fingerprint()}
        try:
            write_atomic(spec.run_dir / RESULT_FILE, (json.dumps(kept_json, indent=2) + "\n").encode())
        except OSError as err:  # the campaign goes on; only a resume would run this mission again
            progress.note(f"mission {result.key}: result not kept in {spec.run_dir}: {err}")
        if result.status != "done":
            progress.note(f"mission {result.key} {result.status}: {result.error}")
        progress.update(result)

    try:
        engine.run(todo, on_result, progress.note)
    finally:
        progress.close()
    return [results[s.key] for s in specs if s.key in results]


def summarize(results: list[MissionResult]) -> dict[str, Any]:
    """``campaign.json``: success rate, cycles, collisions, and the missions that did not finish."""
    summaries = [r.summary for r in results if r.status == "done" and r.summary is not None]
    errors = [{"key": r.key, "status": r.status, "error": r.error} for r in results if r.status != "done"]
    n = len(results)
    cycles = sorted(int(s["cycles"]) for s in summaries)
    failures = [s["seed"] for s in summaries if not s["success"]]
    aborted = [s["seed"] for s in summaries if str(s.get("ended", "")).startswith("aborted")]
    return {
        "runs": n,
        "success_rate": round((len(summaries) - len(failures)) / max(1, n), 4),
        "failures": len(failures) + len(errors),
        "failed_seeds": failures,
        "errors": errors,
        "collisions": sum(int(s["collisions"]) for s in summaries),
        "cycles_min": cycles[0] if cycles else 0,
        "cycles_median": cycles[len(cycles) // 2] if cycles else 0,
        "cycles_max": cycles[-1] if cycles else 0,
        "cycles_histogram": {str(c): cycles.count(c) for c in sorted(set(cycles))},
        # Missions that ended early (after any number of cycles) rather than on the time budget.
        "aborted": len(aborted),
        "aborted_seeds": aborted,
        "max_localization_error_m": max((float(s["max_localization_error_m"]) for s in summaries), default=math.nan),
        "wall_s_total": round(sum(float(s["wall_s"]) for s in summaries), 1),
    }


# Summary fields that depend on the machine, not on the mission.
NONDETERMINISTIC_FIELDS = frozenset({"wall_s"})


def deterministic(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in NONDETERMINISTIC_FIELDS}
