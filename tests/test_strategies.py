"""Steering strategies as one extension point: names, parameters, the registry, and the steering strings
manifest rows hold (those written before strategies had names must resolve to the same strategy)."""
from __future__ import annotations

import pydantic
import pytest

from actvla.steering import STRATEGIES, strategy_of
from schemas.evaluation import SteeringSpec
from schemas.headline import HeadlineConfig
from schemas.pipeline import PipelineConfig
from schemas.steering import (
    PARAMS, GraspSwitchParams, NoneParams, PromptSwitchParams, RelabelParams, ReplaceParams, TliParams, parse_key, probe_list, strategy_named,
)
from schemas.synthesis import SynthesisConfig

# every steering string the mode flags (--mode, --relabel-backdrop, --grasp-map, --hide-a-object, --scale,
# --layer) wrote into synthetic_episodes and lambda_probes, and the strategy each one is now
WRITTEN_BEFORE = {
    "policy:add:scale=1:layers=1..": TliParams(),
    "policy:add:scale=2.5:layers=0,3": TliParams(scale=2.5, layers=(0, 3)),
    "policy:replace:scale=1:layers=1..": ReplaceParams(),
    "scripted:add:scale=1:layers=1..": TliParams(),
    "policy:none": NoneParams(),
    "scripted:none": NoneParams(),
    "policy:relabel:lift=0.05": RelabelParams(),
    "policy:relabel:lift=0.03": RelabelParams(lift_m=0.03),
    "policy:relabel:lift=0.05:backdrop=b": RelabelParams(backdrop=True),
    "policy:relabel:lift=0.05:grasp=a": RelabelParams(grasp_map="a"),
    "policy:relabel:lift=0.05:grasp=ab:hide=a": RelabelParams(grasp_map="ab", hide_a_object=True),
    "policy:relabel:lift=0.05:backdrop=b:grasp=ab:hide=a": RelabelParams(backdrop=True, grasp_map="ab", hide_a_object=True),
    "policy:relabel:lift=0.05:hide=a": RelabelParams(hide_a_object=True),
}


@pytest.mark.parametrize("key", WRITTEN_BEFORE)
def test_steering_strings_written_before_resolve_to_the_same_strategy_and_are_written_again(key):
    driver, strategy = parse_key(key)
    assert strategy == WRITTEN_BEFORE[key] and driver == key.split(":")[0]
    assert SynthesisConfig(strategies=(strategy,), driver=driver).steering_key() == key  # resumes count these rows


def test_presets_keep_their_recipes_steering_strings():
    """The presets' attempts carry the strings they carried under the mode flags, so their workspaces resume."""
    keys = lambda cfg: [cfg.steering_key(s) for s in cfg.strategies]
    assert keys(PipelineConfig(preset="smoke").synthesize.config) == ["scripted:add:scale=1:layers=1.."]
    assert PipelineConfig(preset="smoke").synthesize.config.strategies[0].lam == 24
    assert keys(PipelineConfig(preset="paper").synthesize.config) == ["policy:add:scale=1:layers=1.."]
    assert keys(PipelineConfig(preset="default").synthesize.config) == [
        "policy:relabel:lift=0.05", "policy:relabel:lift=0.05:grasp=ab", "policy:none"]
    paper = HeadlineConfig(preset="paper")
    assert keys(paper.synthesis) == ["policy:relabel:lift=0.05", "policy:relabel:lift=0.05:backdrop=b",
                                     "policy:relabel:lift=0.05:grasp=ab:hide=a", "policy:none"]
    assert keys(paper.tli_synthesis) == ["policy:add:scale=1:layers=1.."]


def test_evaluation_descriptions_are_the_ones_evaluations_rows_hold():
    latents = "/ws/latents/ck"
    assert [SteeringSpec(strategy=s, latents_file=latents if s.uses_latents else None).describe() for s in (
        TliParams(), ReplaceParams(scale=2, layers=(1, 2), lam=8), PromptSwitchParams(), PromptSwitchParams(lam=3),
        RelabelParams(), RelabelParams(backdrop=True), GraspSwitchParams(lift_m=0.04))] == [
        "latents(add, scale=1, layers=1.., lam=λ, file=ck)", "latents(replace, scale=2, layers=1,2, lam=8, file=ck)",
        "prompt_switch(q=λ)", "prompt_switch(q=3)", "relabel(lift=0.05)", "relabel(lift=0.05, backdrop=b)",
        "grasp_switch(lift=0.04)"]
    with pytest.raises(pydantic.ValidationError, match="strategy 'none' is the plain policy"):
        SteeringSpec(strategy=NoneParams())
    with pytest.raises(pydantic.ValidationError, match="strategy 'tli' needs latents_file"):
        SteeringSpec(strategy=TliParams())


def test_one_registry_names_every_strategy_and_refuses_unknown_names_and_parameters():
    assert list(STRATEGIES) == list(PARAMS) == ["tli", "replace", "prompt-switch", "relabel", "grasp-switch", "none"]
    assert {name: strategy_of(strategy_named(name)).privileged for name in PARAMS} == {
        "tli": False, "replace": False, "prompt-switch": False, "relabel": True, "grasp-switch": False, "none": False}
    with pytest.raises(ValueError, match="unknown steering strategy 'juggle'; choose one of tli, replace, prompt-switch, "
                       "relabel, grasp-switch, none"):
        strategy_named("juggle")
    with pytest.raises(ValueError, match="'prompt-switch' has no parameter 'scale'; its parameters: lam"):
        strategy_named("prompt-switch", {"scale": "2"})
    with pytest.raises(pydantic.ValidationError, match="does not match any of the expected tags: 'tli', 'replace'"):
        SynthesisConfig(strategies=[{"name": "juggle"}])  # a preset naming an unknown strategy
    with pytest.raises(pydantic.ValidationError, match="Extra inputs are not permitted"):
        SynthesisConfig(strategies=[{"name": "none", "lam": 3}])
    with pytest.raises(ValueError, match="names no steering strategy"):
        parse_key("policy:juggle")


def test_a_probe_list_names_strategies_with_their_parameters_and_shares_set_ones():
    assert probe_list("tli,relabel:backdrop=true,none", {"scale": "2", "layers": ("1", "2")}) == (
        TliParams(scale=2, layers=(1, 2)), RelabelParams(backdrop=True), NoneParams())
    assert probe_list("tli:lam=8,tli:lam=16") == (TliParams(lam=8), TliParams(lam=16))
    with pytest.raises(pydantic.ValidationError, match=r"lists the same strategy twice \(add:scale=1:layers=1..\)"):
        SynthesisConfig(strategies=probe_list("tli:lam=8,tli:lam=8"))


def test_every_strategys_steering_key_reads_back_as_that_strategy():
    """A new strategy's rows resume like the old ones: its key parses back into it, parameters included."""
    for strategy in [*(strategy_named(name) for name in PARAMS), GraspSwitchParams(lift_m=0.03)]:
        assert parse_key(strategy.key("policy")) == ("policy", strategy), strategy
