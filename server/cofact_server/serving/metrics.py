"""Prometheus metrics, named after Triton's (request success/failure, queue, compute, batch size)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
AFTER_READY_KINDS = ("shape", "compile", "capture")


class ServerMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.request_success = Counter("cofact_request_success", "Requests answered with actions", ["transport"],
                                       registry=r)
        self.request_failure = Counter("cofact_request_failure", "Requests answered with an error",
                                       ["transport", "reason"], registry=r)
        self.queue_duration = Histogram("cofact_queue_duration_seconds", "Time a request waited for its batch",
                                        buckets=LATENCY_BUCKETS, registry=r)
        self.compute_duration = Histogram("cofact_compute_duration_seconds", "Model time per batch",
                                          buckets=LATENCY_BUCKETS, registry=r)
        self.request_duration = Histogram("cofact_request_duration_seconds",
                                          "End-to-end server time per request (decode to reply)", ["transport"],
                                          buckets=LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram("cofact_batch_size", "Requests per model batch", buckets=BATCH_BUCKETS,
                                    registry=r)
        self.inflight = Gauge("cofact_inflight_requests", "Requests accepted and not yet answered", registry=r)
        self.queued = Gauge("cofact_queued_requests", "Requests waiting for a batch", registry=r)
        self.model_info = Info("cofact_model", "The served checkpoint", registry=r)
        self.ready = Gauge("cofact_ready", "1 when the model is loaded and warmed", registry=r)
        self.after_ready = Counter("cofact_after_ready", "Shapes (row bucket x prefix length) first met after /readyz "
                                   "(kind=shape), and the compiles and CUDA graph captures they caused while serving",
                                   ["kind"], registry=r)
        for kind in AFTER_READY_KINDS:
            self.after_ready.labels(kind)  # exposed at 0 from the start

    def render(self) -> bytes:
        return generate_latest(self.registry)


def merge_expositions(front: bytes, replicas: dict[str, bytes]) -> bytes:
    """One Prometheus exposition: the front's samples, then each replica's with replica="<id>"."""
    families: dict[str, list[str]] = {}
    headers: dict[str, list[str]] = {}
    for source, text in [(None, front), *replicas.items()]:
        family = None
        for line in text.decode().splitlines():
            if line.startswith("# HELP ") or line.startswith("# TYPE "):
                family = line.split()[2]
                if line.startswith("# TYPE ") or family not in headers:
                    headers.setdefault(family, [])
                    if line not in headers[family]:
                        headers[family].append(line)
                families.setdefault(family, [])
                continue
            if not line or family is None:
                continue
            if source is not None:
                name, brace, rest = line.partition("{")
                if brace:
                    line = f'{name}{{replica="{source}",{rest}'
                else:
                    name, _, value = line.partition(" ")
                    line = f'{name}{{replica="{source}"}} {value}'
            families[family].append(line)
    out = []
    for family, samples in families.items():
        out += headers.get(family, []) + samples
    return ("\n".join(out) + "\n").encode()
