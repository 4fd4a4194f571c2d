"""Typed method specs and the execution context: a name is parsed once into a
:class:`MethodSpec`; the wrapper tells its strategy an :class:`ExecutionContext` and a
:class:`DecisionStep`, never the env."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import geoaac_gym
from geoaac_gym import ChunkedExecutionWrapper, ChunkPrediction, Decision
from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors import (
    GeoAACLatency,
    HorizonSelector,
    MethodKind,
    MethodSpec,
    describe_label,
    make_selector,
    method_spec,
)

RESULTS = Path(__file__).resolve().parents[1] / "results" / "study"


def committed_labels() -> set[str]:
    labels: set[str] = set()
    for path in sorted(RESULTS.glob("*/episodes.jsonl.gz")):
        with gzip.open(path, "rt") as f:
            labels |= {json.loads(line)["method"] for line in f if line.strip()}
    return labels


def test_every_committed_label_parses_to_itself():
    labels = committed_labels()
    assert len(labels) > 40  # the study's methods: the test reads them
    for label in labels:
        assert method_spec(label).label == label
        assert make_selector(label).spec == method_spec(label)


@pytest.mark.parametrize(
    ("label", "kind", "family", "samples"),
    [
        ("fixed-8", MethodKind.FIXED, "fixed", 0),
        ("geoaac[alpha=16.0,k_min=4]", MethodKind.ADAPTIVE, "geoaac", 0),
        ("geoaac-uncorrected", MethodKind.ADAPTIVE, "geoaac", 0),
        ("geoaac-latency", MethodKind.OURS, "geoaac", 0),
        ("geoaac-scaled[alpha=11.3]", MethodKind.OURS, "geoaac", 0),
        ("ms[move_threshold=2.0]", MethodKind.ADAPTIVE, "ms", 20),
        ("ms[num_samples=8]", MethodKind.ADAPTIVE, "ms", 8),
        ("sa[attention_step=5]", MethodKind.ADAPTIVE, "sa", 0),
        ("shuffled[of=learned[path=mt10]]", MethodKind.CONTROL, "learned", 0),
        ("learned[path=mt10-nogeometry]", MethodKind.LEARNED, "learned", 0),
        ("phase-reference[far=4,near=12]", MethodKind.PRIVILEGED, "phase-reference", 0),
    ],
)
def test_a_spec_says_kind_family_and_cost(label, kind, family, samples):
    spec = method_spec(label)
    assert (spec.kind, spec.family, spec.samples_per_decision) == (kind, family, samples)
    assert MethodSpec.from_record({"method": label, **spec.record_fields()}) == spec


def test_kinds_say_what_is_ours_and_what_adapts():
    assert [k.value for k in MethodKind if k.is_ours] == ["ours", "learned"]
    assert [k.value for k in MethodKind if k.is_adaptive] == ["adaptive", "ours", "learned"]
    assert method_spec("fixed-12").fixed_horizon == 12 and method_spec("ms").fixed_horizon is None


def test_the_label_is_a_function_of_the_options_however_built():
    assert GeoAACLatency(k_min=2).spec == method_spec("geoaac-latency[k_min=2]")
    assert make_selector("geoaac", alpha=1.5).spec == method_spec("geoaac[alpha=1.5]")
    assert method_spec("shuffled[of=ms,horizons=4:3]").label == "shuffled[of=ms]"
    assert method_spec("learned[path=/somewhere/else/mt10]").label == "learned[path=mt10]"


def test_an_unknown_label_from_old_records_is_an_adaptive_rule_and_a_bad_name_fails():
    spec = describe_label("halfway[fraction=0.25]")
    assert (spec.kind, spec.base, spec.option("fraction")) == (MethodKind.ADAPTIVE, "halfway", 0.25)
    with pytest.raises(ValueError, match="unknown selector 'halfway'"):
        method_spec("halfway")
    with pytest.raises(ValueError, match="an episode record without its method's fields"):
        MethodSpec.from_record({"method": "fixed-8"})


# --- the execution context -------------------------------------------------------------------


class Recorder(HorizonSelector):
    """Keeps what the wrapper told it (the test's window on the context)."""

    name = "recorder"
    stateful = True

    def __init__(self) -> None:
        self.seeds: list[int | None] = []
        self.steps: list[DecisionStep] = []

    def reset(self, seed: int | None = None) -> None:
        self.seeds.append(seed)

    def _select(self, pred, layout, step):
        self.steps.append(step)
        return Decision(3, {}, pred.actions[:5] + 1.0)  # replace the first 5 actions


def test_the_wrapper_binds_its_context_and_reports_each_step():
    selector = Recorder()
    env = geoaac_gym.make("mujoco/Reacher-v5", selector=selector, chunk_size=8)
    assert selector.context == env.context
    assert env.context == ExecutionContext(
        chunk_size=8, layout=env.layout, max_episode_steps=50, control_rate=50.0
    )
    env.reset(seed=7)
    chunks = [np.full((8, 2), 0.1 * i) for i in range(3)]
    for chunk in chunks:
        _, _, _, _, info = env.step({"actions": chunk})
    assert selector.seeds == [7]
    assert [(s.decision, s.env_steps) for s in selector.steps] == [(0, 0), (1, 3), (2, 6)]
    assert selector.steps[0].tail is None
    # the tail is the executed chunk (the decision's actions in place of the first five)
    np.testing.assert_array_equal(
        selector.steps[2].tail, np.r_[chunks[1][3:5] + 1.0, chunks[1][5:]]
    )
    np.testing.assert_array_equal(info["executed_chunk"][:5], chunks[2][:5] + 1.0)
    env.reset(seed=8)
    assert env.decision_step().decision == 0 and env.decision_step().tail is None
    with pytest.raises(ValueError, match="give each ChunkedExecutionWrapper its own selector"):
        ChunkedExecutionWrapper(gym.make("Reacher-v5"), selector, chunk_size=8)


def test_decision_actions_shorter_than_the_horizon_are_refused():
    env = ChunkedExecutionWrapper(gym.make("Reacher-v5"), "fixed-4", chunk_size=8)
    env.reset(seed=0)
    pred = ChunkPrediction(np.zeros((8, 2)))
    with pytest.raises(ValueError, match=r"horizon=4 <= k <= chunk_size=8, got \(3, 2\)"):
        env.step_with_decision(pred, Decision(4, {}, np.zeros((3, 2))))


def test_the_async_context_counts_the_clamped_steps():
    context = ExecutionContext(chunk_size=16, inference_delay=4, delay_mode="async")
    assert [context.env_steps(h) for h in (1, 8, 16)] == [5, 8, 12]
    assert ExecutionContext(chunk_size=16, inference_delay=4).env_steps(8) == 12
    with pytest.raises(ValueError, match="delay_mode must be one of"):
        ExecutionContext(chunk_size=16, delay_mode="later")


def test_a_privileged_reference_reads_the_simulator_through_its_probe_only():
    env = geoaac_gym.make("metaworld/reach-v3", selector="phase-reference[near=4,far=12]")
    env.reset(seed=0)
    step = env.decision_step()
    assert isinstance(step.privileged, float) and step.privileged > 0.06
    assert not any(isinstance(v, gym.Env) for v in vars(env.selector).values())


def test_samples_per_decision_is_the_specs_and_old_style_settings_still_work():
    from geoaac_gym.selectors import MultiSample

    assert (
        MultiSample(num_samples=8).samples_per_decision
        == 8
        == MultiSample(num_samples=8).num_samples
    )
    with pytest.warns(DeprecationWarning, match="override the classmethod _samples"):

        class Sampler(HorizonSelector):
            name = "sampler"
            required_fields = ("samples",)
            samples_per_decision = 5

            def _select(self, pred, layout, step):
                return Decision(1)

    assert Sampler().samples_per_decision == 5 == Sampler.describe({}).samples_per_decision
