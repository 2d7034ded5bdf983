"""cofact_lab.reach_report's pooled comparison across confounder cells: what it pools, against which arm, and its test."""


import pytest

from cofact_client.paired_stats import mcnemar_exact
from cofact_lab import reach_report


def cell(**outcomes: list[int]) -> tuple[dict, dict]:
    """A cell whose plain fine-tune has these conflict outcomes (one list of 0/1 per intervention, episode i at i)."""
    table = {name: {"conflict": {"outcomes": {str(i): bool(o) for i, o in enumerate(out)}}}
             for name, out in outcomes.items()}
    return {}, {"plain": {"table": table}}


def test_pooled_difference_counts_every_cells_discordant_episodes_against_the_arm_asked():
    cells = {
        "size_s0": cell(none=[0, 0, 0, 1, 1, 0], cfg=[1, 0, 0, 1, 1, 0], opg=[1, 1, 1, 1, 0, 0]),
        "place_s0": cell(none=[0, 0, 1, 1], cfg=[0, 0, 1, 1], opg=[1, 0, 1, 1]),
        "brightness_s0": cell(none=[1, 1], cfg=[1, 1]),  # no opg here: left out of opg's pool, not counted as 0
    }
    r = reach_report.pooled(cells, "plain", "opg", "conflict", resamples=200)
    # size: opg wins 3 and loses 1 against none; place: wins 1
    assert (r["cells"], r["episodes"], r["only_this"], r["only_none"]) == (2, 10, 4, 1)
    assert r["difference"] == pytest.approx(3 / 10)
    assert r["p_value"] == pytest.approx(mcnemar_exact(1, 4))
    assert r["ci95"][0] <= r["difference"] <= r["ci95"][1]
    vs_cfg = reach_report.pooled(cells, "plain", "opg", "conflict", against="cfg", resamples=200)
    # against cfg, size's first episode is no longer a win
    assert (vs_cfg["only_this"], vs_cfg["only_none"], vs_cfg["difference"]) == (3, 1, pytest.approx(2 / 10))
    assert reach_report.pooled(cells, "cofact", "opg", "conflict") is None


def test_the_pooled_table_and_the_gains_plot_name_the_opg_against_cfg_comparison(tmp_path, monkeypatch):
    cells = {"size_s0": cell(none=[0, 0, 1], cfg=[1, 0, 1], opg=[1, 1, 1], ccr=[0, 0, 1])}
    for c in cells.values():  # the plot reads each cell's own paired figures
        for name in ("cfg", "opg", "ccr"):
            c[1]["plain"]["table"][name]["conflict"]["vs_none"] = {"difference": 0.1, "ci95": [0.0, 0.2]}
    md = reach_report.pooled_md(cells)
    assert "| pi0.5 fine-tune (plain loss) | opg (cfg) | +33.3 [" in md
    assert "| pi0.5 fine-tune (plain loss) | opg (none) | +66.7 [" in md
    assert "CofactVLA" not in md and "opg+ccr" not in md  # nothing measured, no row
    reach_report.plot_gains(cells, tmp_path / "gains.png")
    assert (tmp_path / "gains.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_cells_table_says_how_many_conflict_episodes_ended_on_the_confounders_object():
    """A failure is either an override (the reach ends on the confounder's object) or a reach that ends on neither:
    the table tells them apart, for the control and for every intervention."""
    def split(k: int, n: int, dominant: int) -> dict:
        return {"episodes": n, "successes": k, "success": k / n, "ci95": [0.0, 1.0], "ended_on_dominant": dominant / n,
                "outcomes": {}}

    calib = {"probe": {"swap_changes_pick": 0.9}, "none": {"conflict": split(9, 10, 0), "aligned": split(10, 10, 10)}}
    plain = {"probe": {"swap_changes_pick": 0.4}, "calibration": calib,
             "table": {"none": {"conflict": split(4, 10, 2), "aligned": split(5, 10, 5)},
                       "opg": {"conflict": split(5, 10, 1)}}}
    md = reach_report.cells_md({"size_s1": ({}, {"plain": plain}), "place_s1": ({}, {})})
    rows = md.splitlines()
    assert rows[0].endswith("| conflict: ended on the confounder's object |")
    assert all(r.count("|") == rows[0].count("|") for r in rows)  # every row fills every column
    assert rows[2].endswith("| 90.0 [0, 100] | 100.0 [0, 100] | 0.0 |")  # the control
    assert rows[3].endswith("| 40.0 [0, 100] | 50.0 [0, 100] | 20.0 |")
    assert rows[4].endswith("| opg | 50.0 [0, 100] |  | 10.0 |")
    assert "not run (not started)" in rows[5]


def test_the_cells_table_compares_opg_with_cfg_on_the_same_episodes_in_each_cell():
    """The paper's claim (OPG beats CFG) per cell: OPG's success minus CFG's over the episodes both ran, signed so
    that OPG ahead is positive, only on the splits both were run on."""
    def split(outcomes: list[int]) -> dict:
        k = sum(outcomes)
        return {"episodes": len(outcomes), "successes": k, "success": k / len(outcomes), "ci95": [0.0, 1.0],
                "outcomes": {str(i): bool(o) for i, o in enumerate(outcomes)}}

    calib = {"probe": {"swap_changes_pick": 0.9}, "none": {"conflict": split([1, 1, 1, 1])}}
    plain = {"probe": {"swap_changes_pick": 0.4}, "calibration": calib,
             "table": {"none": {"conflict": split([0, 0, 0, 0]), "aligned": split([1, 1, 1, 1])},
                       "cfg": {"conflict": split([1, 0, 0, 0]), "aligned": split([1, 1, 1, 1])},
                       "opg": {"conflict": split([1, 1, 1, 0])}}}
    rows = reach_report.cells_md({"size_s1": ({}, {"plain": plain})}).splitlines()
    assert all(r.count("|") == rows[0].count("|") for r in rows)
    assert rows[-1].startswith("| | | | opg against cfg | +50.0 [")
    assert rows[-1].endswith("(p=0.5) |  | |")  # 2 episodes only OPG solved: exact McNemar p = 0.5; no aligned opg
    cfg_only = {**plain, "table": {k: v for k, v in plain["table"].items() if k != "opg"}}
    assert "opg against cfg" not in reach_report.cells_md({"size_s1": ({}, {"plain": cfg_only})})


def test_the_why_table_sets_opgs_gain_beside_what_the_failing_episodes_chunks_reach(tmp_path, monkeypatch):
    """Per diagnosed cell: OPG's gain, and the points the failing episodes' chunks would recover at the benchmark's
    gamma (failures / episodes x the rise of their on-target share from gamma 0), also net of the succeeding episodes'
    chunks it moves off the target; r across the rows."""
    import json

    monkeypatch.setattr(reach_report, "CONF", tmp_path)
    cells = {}
    for i, (key, gain, rise) in enumerate([("size_s0", 0.01, 0.0), ("place_s0", 0.09, 0.2), ("size_s1", 0.05, 0.1)]):
        on = {"0": 0.2, "2": 0.2 + rise, "5": 0.3, "10": 0.5}
        group = {"perp_ratio_mean": 0.1 * (i + 1), "angle_deg_mean": 5.0, "swap_changes_pick": 0.25, "on_target": on}
        (tmp_path / key).mkdir()
        # guidance moves half as many of the 50 succeeding episodes' chunks off the target
        succeed = {"on_target": {"0": 0.8, "2": 0.8 - rise / 2, "5": 0.8, "10": 0.8}}
        (tmp_path / key / "diagnosis.json").write_text(json.dumps({"plain": {
            "fail": {"episodes": 150, "first": group, "all": group},
            "succeed": {"episodes": 50, "first": succeed, "all": succeed}}}))
        conflict = {"episodes": 200, "successes": 50, "success": 0.25, "ended_on_dominant": 0.6}
        cells[key] = ({}, {"plain": {"gamma": 2.0, "table": {
            "none": {"conflict": conflict},
            "opg": {"conflict": {**conflict, "vs_none": {"difference": gain, "ci95": [gain - 0.03, gain + 0.03]}}}}}})
    cells["brightness_s0"] = ({}, {"plain": cells["size_s0"][1]["plain"]})  # no diagnosis: not a row
    rows = reach_report.why_rows(cells)
    assert [r["cell"] for r in rows] == ["size_s0", "place_s0", "size_s1"]
    assert rows[1]["overridden"] == pytest.approx(120 / 150)  # 0.6 x 200 of the 150 failures
    assert rows[1]["recoverable"] == pytest.approx(150 / 200 * 0.2)
    assert rows[1]["net"] == pytest.approx((150 * 0.2 - 50 * 0.1) / 200)
    md = reach_report.why_md(cells)
    assert "| place_s0 | plain | 25.0 | 80% of 150 | +9.0 [+6.0, +12.0] | 0.200, 5.0 | 25% | 20% / 40% / 50% | +15.0; +15.0 | +12.5; +12.5 |" in md
    # the gain rises with the recovered points exactly; a figure that is the same in every row has no r
    assert "recovered points r = +1.00" in md and "orthogonal share r = +0.50" in md  # x 1, 2, 3 against y 1, 9, 5
    assert "confounder's object" not in md.split("\n\n")[-1]
