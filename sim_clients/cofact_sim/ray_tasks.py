"""Episodes as Ray tasks: a bounded number in flight, results handed back to the driver in
completion order, so the driver alone writes the episode log. A task whose worker dies is
retried by Ray; one whose retries run out becomes an error record."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any


def run_on_ray(task: Callable[..., dict[str, Any]], jobs: Sequence[tuple], max_in_flight: int | None,
               on_record: Callable[[dict[str, Any]], None], error_record: Callable[[tuple, str], dict[str, Any]],
               address: str | None = None) -> None:
    """Run task(*job) for every job; max_in_flight None: as many as the cluster has CPUs."""
    import ray

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=3)(task)
    limit = max_in_flight or max(1, int(ray.cluster_resources().get("CPU", 1)))
    queue, pending = list(jobs), {}
    while queue or pending:
        while queue and len(pending) < limit:
            job = queue.pop(0)
            pending[remote.remote(*job)] = job
        (ref,), _ = ray.wait(list(pending), num_returns=1)
        job = pending.pop(ref)
        try:
            record = ray.get(ref)
        except ray.exceptions.RayError as exc:  # retries exhausted: an error, not a failure
            record = error_record(job, f"{type(exc).__name__}: {exc}"[:2000])
        on_record(record)
