"""Merging the front's and the replicas' Prometheus text into one valid exposition."""

from prometheus_client.parser import text_string_to_metric_families

from cofact_server.serving.metrics import ServerMetrics, merge_expositions


def test_merged_exposition_parses_and_labels_each_replica():
    front, a, b = ServerMetrics(), ServerMetrics(), ServerMetrics()
    front.request_success.labels("ws").inc(3)
    a.batch_size.observe(4)
    b.batch_size.observe(2)
    b.batch_size.observe(8)
    merged = merge_expositions(front.render(), {"r1": a.render(), "r2": b.render()}).decode()
    families = {f.name: f for f in text_string_to_metric_families(merged)}  # raises on an invalid exposition
    counts = {s.labels.get("replica"): s.value for s in families["cofact_batch_size"].samples
              if s.name == "cofact_batch_size_count"}
    assert counts == {None: 0.0, "r1": 1.0, "r2": 2.0}
    success = [s for s in families["cofact_request_success"].samples if s.name == "cofact_request_success_total"]
    assert [(s.labels, s.value) for s in success] == [({"transport": "ws"}, 3.0)]
    assert merged.count("# TYPE cofact_batch_size histogram") == 1
