"""One recorded episode: an environment run on the client runtime, its outcome written into its log
record. Also the one place error records are built, for an episode that raised and for one whose
worker failed before it could say anything (a crashed process, a Ray task out of retries). Every
record carries the smoothness of what ran (cofact_client.runtime.smoothness: the chunk seams and the
mean jerk; the environment's `smoothness_dims` and `jerk_order` say which action dims and which
difference, by default all dims and the second, for velocity-like actions)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from cofact_client.runtime import ChunkBroker, Runtime, SmoothnessMeter
from cofact_client.vocabulary import PARAMETERS, intervention_label


def error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def error_record(condition: str, task_id: int, episode: int, error: str, **fields: Any) -> dict[str, Any]:
    """The log record of an episode that could not run (the rate counts it as a failure)."""
    return {"condition": condition, "task_id": task_id, "episode": episode, **fields, "status": "error",
            "success": False, "steps": 0, "error": error}


def run_recorded(runtime: Runtime, broker: ChunkBroker, record: dict[str, Any],
                 on_error: Callable[[Exception], None] | None = None) -> dict[str, Any]:
    """Run one episode and add its outcome to `record`: status success/failure/error, steps, wall time, the
    error, the parameters the server applied (its replies' "cofact" map; the record's own where none came
    back) with the intervention they are (`intervention`: none, opg+ccr, ... or the values where they are no
    preset's) and the environment's own fields. `on_error` is told the exception an episode ended in."""
    env = runtime.environment
    meter = SmoothnessMeter(broker, getattr(env, "jerk_order", 2), getattr(env, "smoothness_dims", None))
    runtime.subscribers.append(meter)
    t0 = time.perf_counter()
    error = None
    try:
        status = "success" if runtime.run_episode().success else "failure"
    except Exception as exc:  # noqa: BLE001  (the policy call failed after the client's retries)
        status, error = "error", error_text(exc)
        if on_error is not None:
            on_error(exc)
    applied = (broker.last_reply or {}).get("cofact") or {}
    record.update({k: applied.get(k, record.get(k)) for k in PARAMETERS})
    record["intervention"] = intervention_label(record.get("mode"), record.get("gamma"), record.get("beta"))
    record.update(status=status, success=status == "success", steps=runtime.steps, wall_s=time.perf_counter() - t0,
                  error=error)
    record.update(meter.figures())
    record.update(env.record())
    return record
