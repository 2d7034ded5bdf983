"""The state probe on the bundled libero-object policy, served on loopback, in LIBERO-object's own scene: every
request is asked again under each variant with its noise seed, and the summary is what the requests say."""

import json

import numpy as np
import pytest

from cofact_lab.libero_state_probe import VARIANTS
from cofact_lab.libero_state_probe import main as probe_main
from conftest import start_server

pytestmark = pytest.mark.libero


def test_the_probe_asks_every_variant_at_every_request_and_sums_them_up(tmp_path, capsys):
    server = start_server(tmp_path, "--ckpt", "libero-object", "--grpc-port", "-1")
    try:
        probe_main(["--port", str(server.port), "--task", "0", "--episodes", "0", "--max-steps", "10",
                    "--out", str(tmp_path / "probe")])
    finally:
        server.stop()
    summary = json.loads((tmp_path / "probe" / "summary.json").read_text())
    (episode,) = json.loads((tmp_path / "probe" / "requests.json").read_text())
    assert episode["steps"] == 10 and [r["step"] for r in episode["requests"]] == [0, 5]  # 5 actions a chunk
    for r in episode["requests"]:
        assert sorted(r["moves"]) == sorted(VARIANTS) and all(np.isfinite(list(r["moves"].values())))
    # the policy answers its cameras: black images move its first reach
    assert summary["black_images_move"] > 0.05
    shifts = [np.mean([r["moves"][n] for r in episode["requests"]]) for n in VARIANTS if n != "black images"]
    assert summary["state_shift_move"] == pytest.approx(np.mean(shifts))
    assert summary["checkpoint"].endswith("libero-object") and summary["requests"] == 2
    assert (tmp_path / "probe" / "state_probe.png").stat().st_size > 1000
    assert "ratio" in capsys.readouterr().out
