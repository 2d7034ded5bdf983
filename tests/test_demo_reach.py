"""`make demo`'s reach comparison (cofact_lab/demo.py) on the bundled reach checkpoints, at a few episodes: its
header says how many episodes each row ran, and each row's successes/episodes agree with it."""

import argparse
import re

import pytest

pytestmark = pytest.mark.slow


def test_the_header_counts_the_episodes_each_row_ran(tmp_path, capsys):
    from cofact_lab.demo import reach_comparison

    assert reach_comparison(argparse.Namespace(reach_episodes=3, control_episodes=2, out=str(tmp_path))) == 0
    out = capsys.readouterr().out
    assert "3 paired conflict episodes per fine-tune cell, 2 for the control" in out
    rows = [line for line in out.splitlines() if "(reach" in line]
    counts = {re.search(r"\((reach[\w-]*)\s*\)", row)[1]: re.findall(r"\((\d+)/(\d+)\)", row) for row in rows}
    assert {n for _, n in counts["reach-control"]} == {"2"}
    assert {n for _, n in counts["reach-plain"]} == {"3"} and {n for _, n in counts["reach"]} == {"3"}
