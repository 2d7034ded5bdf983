"""One meaning of an intervention's name everywhere: the vocabulary pins each name's server mode, gamma and beta;
cofact-client's --mode, lerobot's cofact_mode and the records say what was applied, so `none` is plain pi0.5
whatever a server's or a checkpoint's defaults are."""

import argparse
import json
import subprocess
import sys

import pytest
import torch

from cofact_client import cli_args
from cofact_client.vocabulary import (
    INTERVENTIONS,
    PRESETS,
    UnknownIntervention,
    intervention_label,
    intervention_params,
    uses,
)

PLAIN = {"mode": "none", "gamma": 0.0, "beta": 0.0}


def test_every_name_pins_its_mode_gamma_and_beta_and_none_is_plain():
    from cofact_server.model.method.guidance import GUIDANCE_MODES

    assert set(INTERVENTIONS) == {"none", "cfg", "opg", "ccr", "opg+ccr", "add", "sub"}
    assert {PRESETS[n]["mode"] for n in INTERVENTIONS} == set(GUIDANCE_MODES)  # every server mode has a name
    assert all(set(PRESETS[n]) == {"mode", "gamma", "beta"} for n in INTERVENTIONS)
    assert intervention_params("none") == PLAIN
    assert intervention_params("opg+ccr") == {"mode": "opg", "gamma": 2.0, "beta": 0.15}
    # strengths set only the parts a name turns on: none stays plain, opg never gets CCR, ccr never guides
    assert intervention_params("none", gamma=3.0, beta=0.5) == PLAIN
    assert intervention_params("opg", gamma=3.0, beta=0.5) == {"mode": "opg", "gamma": 3.0, "beta": 0.0}
    assert intervention_params("ccr", gamma=3.0, beta=0.1) == {"mode": "none", "gamma": 0.0, "beta": 0.1}
    assert intervention_params("opg+ccr", 1.0, 0.2) == {"mode": "opg", "gamma": 1.0, "beta": 0.2}
    assert uses("none") == () and uses("cfg") == ("gamma",) and uses("opg+ccr") == ("gamma", "beta")
    with pytest.raises(UnknownIntervention, match="expected one of none, ccr, opg, opg\\+ccr"):
        intervention_params("none+ccr")


def test_a_label_names_the_applied_parameters_and_never_two_sets_alike():
    assert [intervention_label(**PRESETS[n]) for n in INTERVENTIONS] == list(INTERVENTIONS)
    triples = [("opg", 2.0, 0.0), ("opg", 2.0, 0.15), ("opg", 3.0, 0.15), ("none", 2.0, 0.15), ("none", 0.0, 0.15),
               ("none", 0.0, 0.0), ("cfg", 2.0, 0.1), ("opg", 2.0, 0.1)]
    labels = [intervention_label(*t) for t in triples]
    assert len(set(labels)) == len(triples)
    assert labels[:2] == ["opg", "opg+ccr"] and labels[2] == "opg+ccr (gamma 3, beta 0.15)"
    assert labels[6] == "cfg+ccr (gamma 2, beta 0.1)" and intervention_label("opg", None, None).endswith("unknown)")


def client_args(*argv):
    p = argparse.ArgumentParser()
    cli_args.add_intervention_arguments(p)
    return p.parse_args(list(argv))


def test_a_client_mode_sends_its_whole_parameter_set():
    assert cli_args.cofact_overrides(client_args("--mode", "none")) == PLAIN  # not the server's beta
    assert cli_args.cofact_overrides(client_args("--mode", "opg")) == {"mode": "opg", "gamma": 2.0, "beta": 0.0}
    assert cli_args.cofact_overrides(client_args("--mode", "ccr")) == {"mode": "none", "gamma": 0.0, "beta": 0.15}
    # what a command line gives is sent as given; the records then name it by what it is
    explicit = cli_args.cofact_overrides(client_args("--mode", "none", "--beta", "0.15"))
    assert intervention_label(**explicit) == "ccr"
    assert cli_args.cofact_overrides(client_args("--gamma", "1")) == {"gamma": 1.0}  # no --mode: the server's rest
    meta = {"modes": ["none", "opg", "cfg", "add", "sub"], "defaults": {"mode": "opg", "gamma": 2.0, "beta": 0.15}}
    assert cli_args.applied_defaults(cli_args.cofact_overrides(client_args("--mode", "none")), meta) == PLAIN
    problem = cli_args.check_params_against_metadata(cli_args.cofact_overrides(client_args("--mode", "opgg")), meta)
    assert "expected one of none, ccr, opg, opg+ccr, cfg, add, sub" in problem


@pytest.mark.slow
def test_reach_mode_none_is_plain_against_a_server_whose_default_has_ccr(server, tmp_path):
    """The shared test server runs with cofact-serve's defaults (opg, gamma 2, beta 0.15): `--mode none` once
    inherited beta 0.15 (CCR on) and was recorded as none."""
    out = tmp_path / "reach"
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--port", str(server.port), "--split",
                           "conflict", "--episodes", "1", "--mode", "none", "--out", str(out), "--wait-s", "30"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {k: record[k] for k in PLAIN} == PLAIN and record["intervention"] == "none"
    assert record["requested"] == PLAIN
    settings = json.loads((out / "settings.json").read_text())
    assert {k: settings[k] for k in PLAIN} == PLAIN
    assert json.loads((out / "summary.json").read_text())["parameters"] == "none: mode none, gamma 0, beta 0"


def test_lerobots_cofact_mode_none_is_lerobots_pi05_whatever_the_checkpoint_saved():
    """The bundled reach checkpoint saves cofact_gamma 2 and cofact_beta 0.15; --policy.cofact_mode=none alone
    (lerobot-eval's flag) gives lerobot's own pi0.5 actions, and opg keeps no CCR."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from test_lerobot_tools import REACH, lerobot_policy, reach_batch

    saved = json.loads((__import__("pathlib").Path(REACH) / "config.json").read_text())
    assert (saved["cofact_mode"], saved["cofact_gamma"], saved["cofact_beta"]) == ("opg+ccr", 2.0, 0.15)
    pre, _, policy = lerobot_policy(REACH, "--cofact_mode=none")
    assert vars(policy.config.cofact_params())["beta"] == 0.0
    batch = reach_batch(pre)
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(1))
    stock = PI05Policy.predict_action_chunk(policy, batch, noise=noise)
    assert torch.allclose(policy.predict_action_chunk(batch, noise=noise), stock, atol=1e-5)
    policy.config.cofact_mode = "opg"
    params = policy.config.cofact_params()
    assert (params.mode, params.gamma, params.beta) == ("opg", 2.0, 0.0)
    policy.config.cofact_mode = "opg+ccr"
    assert policy.config.cofact_params().beta == 0.15
    assert policy.config.ccr_strength == 0.15  # the training forward's CCR strength
