"""The second round's rules: the shuffled null control, the latency-aware and scaled GeoAAC
variants (ours), the privileged phase reference, and the sweep that fills a control's counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tiny_policies import saved_random_policy

import geoaac_gym
from geoaac_gym import ChunkBatch, ChunkPrediction
from geoaac_gym.envs.task_phase import PhaseReference, contact_distance
from geoaac_gym.execution import DecisionStep
from geoaac_gym.harness.evaluation import TIMING_FIELDS
from geoaac_gym.harness.sweep import SweepSpec, control_selectors, run_sweep
from geoaac_gym.selectors import GeoAAC, GeoAACLatency, GeoAACScaled, Shuffled, make_selector
from geoaac_gym.selectors.controls import format_horizon_counts, parse_horizon_counts

TASK = "metaworld/reach-v3"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def uniform(seed: int, decision: int) -> float:
    """The draw the control documents: SeedSequence([seed, decision, 0x5EED]), PCG64."""
    sequence = np.random.SeedSequence([seed, decision, 0x5EED])
    return float(np.random.Generator(np.random.PCG64(sequence)).random())


def chunk(horizon: int = 16, dim: int = 4) -> ChunkPrediction:
    return ChunkPrediction(np.zeros((horizon, dim)))


# --- shuffled ----------------------------------------------------------------------------------


def test_shuffled_is_the_inverse_cdf_of_the_counts_at_seeded_draws():
    # counts {4: 3, 12: 1}: F = 0.75 at 4, 1 at 12, so u < 0.75 -> 4, else 12
    control = Shuffled(of="geoaac", horizons="4:3/12:1")
    env = geoaac_gym.make(TASK, selector=control)
    env.reset(seed=77)

    def horizons():
        return [control.select(chunk(), step=DecisionStep(decision=j)).horizon for j in range(40)]

    got = horizons()
    expected = [4 if uniform(77, j) < 0.75 else 12 for j in range(40)]
    assert got == expected
    assert set(got) == {4, 12}  # both horizons are drawn in 40 decisions
    env.reset(seed=77)  # the same episode again: the same horizons
    assert horizons() == expected
    env.reset(seed=78)
    assert horizons() != expected


def test_two_controls_draw_the_same_numbers_paired():
    a = Shuffled(of="geoaac", horizons="2:1/8:1")
    b = Shuffled(of="sa", horizons="5:1/6:1/7:1/12:1")
    for control in (a, b):
        geoaac_gym.make(TASK, selector=control).reset(seed=5)
    steps = [DecisionStep(decision=j) for j in range(10)]
    draws_a = [a.select(chunk(), step=step).diagnostics["draw"] for step in steps]
    draws_b = [b.select(chunk(), step=step).diagnostics["draw"] for step in steps]
    assert draws_a == draws_b == [uniform(5, j) for j in range(10)]


def test_shuffled_label_omits_the_counts_and_errors_name_the_problem():
    assert make_selector("shuffled[of=geoaac,horizons=4:3/12:1]").label == "shuffled[of=geoaac]"
    with pytest.raises(ValueError, match="has no horizon distribution"):
        Shuffled(of="ms").select(chunk())
    with pytest.raises(ValueError, match="draws horizons up to 12, but the chunk holds 8"):
        Shuffled(of="ms", horizons="12:1").select(chunk(8))
    with pytest.raises(ValueError, match="horizons must be counts per horizon"):
        make_selector("shuffled[of=ms,horizons=0:3]")
    with pytest.raises(ValueError, match="of must be the label of a method"):
        Shuffled(of=" ")
    with pytest.raises(ValueError, match="its brackets do not match"):
        make_selector("shuffled[of=geoaac[k_min=2,horizons=4:1]")


def test_a_control_of_a_configured_method_keeps_its_brackets():
    # The commas inside of='s brackets belong to the method's label, not to the control's options.
    name = "shuffled[of=geoaac[alpha=16.0,k_min=4],horizons=4:3/12:1]"
    control = make_selector(name)
    assert (control.of, control.horizons) == ("geoaac[alpha=16.0,k_min=4]", {4: 3, 12: 1})
    assert control.label == "shuffled[of=geoaac[alpha=16.0,k_min=4]]"
    assert make_selector(control.label).label == control.label
    assert parse_horizon_counts({12: 1, 4: 0, 5: 2}) == {4: 0, 5: 2, 12: 1}


@settings(max_examples=50, deadline=None)
@given(
    st.dictionaries(st.integers(1, 16), st.integers(0, 5), min_size=1).filter(
        lambda c: sum(c.values()) > 0
    ),
    st.integers(0, 2**31),
)
def test_shuffled_draws_only_horizons_it_has_seen(counts, seed):
    control = Shuffled(of="x", horizons=counts)
    assert parse_horizon_counts(format_horizon_counts(
        [h for h, c in counts.items() for _ in range(c)]
    )) == {h: c for h, c in sorted(counts.items()) if c > 0}  # fmt: skip
    control.reset()
    control._seed = seed  # as a wrapper's reset(seed=seed) would set it
    drawn = {control.select(chunk()).horizon for _ in range(20)}
    assert drawn <= {h for h, c in counts.items() if c > 0}


# --- GeoAAC variants (ours) --------------------------------------------------------------------


def growing_trace(boundary: int, horizon: int = 16, steps: int = 8) -> np.ndarray:
    """Velocities that agree up to ``boundary`` and then grow across denoising steps."""
    v = np.ones((steps, horizon, 4))
    v[:, boundary:] *= np.linspace(1, 3, steps)[:, None, None]
    return v


def test_geoaac_latency_reads_the_executable_part_under_async_and_is_geoaac_otherwise():
    rng = np.random.default_rng(0)
    v = growing_trace(10) + 0.01 * rng.standard_normal((8, 16, 4))
    pred = ChunkPrediction(0.02 * rng.standard_normal((16, 4)), velocities=v)
    paper = GeoAAC(motion_bound=False).select(pred)
    assert paper.diagnostics["k50"] == 11  # the growth starts at action 11 of 16
    for task in (TASK, TASK + "@delay-4"):  # no delay, hold: GeoAAC bit for bit
        env = geoaac_gym.make(task, selector="geoaac-latency[motion_bound=false]")
        assert env.selector.execution_start == 0
        mine = env.selector.select(pred)
        assert mine.horizon == paper.horizon
        np.testing.assert_array_equal(mine.diagnostics["profile"], paper.diagnostics["profile"])
    for mode in ("async", "rtc"):
        env = geoaac_gym.make(f"{TASK}@{mode}-4", selector="geoaac-latency[motion_bound=false]")
        assert env.selector.execution_start == 4
        mine = env.selector.select(pred)
        # the executable part a_5..a_16 has its growth from its 7th action: horizon 7, so
        # execution (actions 5 .. 4 + 7 = 11 of the chunk) ends at the same boundary
        part = GeoAAC(motion_bound=False).select(
            ChunkPrediction(pred.actions[4:], velocities=v[:, 4:])
        )
        assert mine.horizon == part.horizon == 7
        assert mine.diagnostics["execution_start"] == 4
        batch = ChunkBatch(np.stack([pred.actions] * 3), velocities=np.stack([v] * 3))
        assert [d.horizon for d in env.selector.select_batch(batch)] == [7, 7, 7]


def test_geoaac_latency_refuses_two_wrappers_with_other_delays():
    selector = GeoAACLatency()
    geoaac_gym.make(TASK + "@async-4", selector=selector)
    with pytest.raises(ValueError, match="execute from action 4 and 2"):
        geoaac_gym.make(TASK + "@async-2", selector=selector)


def test_geoaac_scaled_is_geoaac_with_its_alpha_and_needs_one():
    rng = np.random.default_rng(1)
    pred = ChunkPrediction(0.5 * rng.standard_normal((16, 4)), velocities=growing_trace(6))
    scaled, paper = GeoAACScaled(alpha=14.5), GeoAAC(alpha=14.5)
    assert scaled.select(pred).horizon == paper.select(pred).horizon
    assert scaled.select(pred).diagnostics["q"] == paper.select(pred).diagnostics["q"] < 1
    assert make_selector("geoaac-scaled[alpha=14.5]").label == "geoaac-scaled[alpha=14.5]"
    with pytest.raises(ValueError, match="missing a required argument: 'alpha'"):
        make_selector("geoaac-scaled")


# --- the privileged phase reference ------------------------------------------------------------


def test_contact_distance_is_the_simulators_gripper_to_object_distance():
    # MetaWorld: from the tool centre between the fingers (the observation's 0:3 is the hand
    # body, 4.5 cm above it) to the object, the observation's 4:7
    env = geoaac_gym.make("metaworld/push-v3", selector="phase-reference")
    obs, _ = env.reset(seed=3)
    tcp = env.unwrapped.tcp_center
    assert np.linalg.norm(obs[0:3] - tcp) == pytest.approx(0.045, abs=2e-3)
    assert contact_distance(env) == pytest.approx(np.linalg.norm(obs[4:7] - tcp), abs=1e-9)
    # reach has no object to handle: the goal
    env = geoaac_gym.make("metaworld/reach-v3", selector="phase-reference")
    env.reset(seed=3)
    sim = env.unwrapped
    assert contact_distance(env) == pytest.approx(np.linalg.norm(sim._target_pos - sim.tcp_center))
    # Fetch: grip_pos (0:3) and object_pos (3:6) of the observation
    env = geoaac_gym.make("robotics/FetchPush-v4", selector="phase-reference")
    obs, _ = env.reset(seed=3)
    state = obs["observation"] if isinstance(obs, dict) else obs
    assert contact_distance(env) == pytest.approx(np.linalg.norm(state[3:6] - state[0:3]), abs=1e-6)


def test_phase_reference_keys_the_horizon_on_contact():
    far_away = geoaac_gym.make("metaworld/push-v3", selector="phase-reference[near=3,far=11]")
    far_away.reset(seed=0)
    decision = far_away.selector.select(chunk(), step=far_away.decision_step())
    assert decision.horizon == 11 and decision.diagnostics["contact"] == 0
    everywhere = geoaac_gym.make("metaworld/push-v3", selector=PhaseReference(3, 11, radius=10.0))
    everywhere.reset(seed=0)
    assert everywhere.selector.select(chunk(), step=everywhere.decision_step()).horizon == 3
    with pytest.raises(ValueError, match="needs its env"):
        PhaseReference().select(chunk())
    shared = PhaseReference()
    geoaac_gym.make("metaworld/push-v3", selector=shared)
    with pytest.raises(ValueError, match="give each ChunkedExecutionWrapper its own"):
        geoaac_gym.make("metaworld/push-v3", selector=shared)
    with pytest.raises(ValueError, match="MetaWorld or Fetch simulator; .* is neither"):
        geoaac_gym.make("mujoco/Reacher-v5", selector="phase-reference")


# --- the sweep fills a control's counts ----------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def test_a_sweep_runs_controls_after_their_method_with_its_counts(checkpoint, tmp_path):
    spec = SweepSpec(
        str(checkpoint), [TASK], ["geoaac", "shuffled[of=geoaac]"], episodes=3, seed=4,
        num_envs=2, max_episode_steps=40,
    )  # fmt: skip
    episodes = run_sweep(spec, tmp_path / "run", block_size=2)
    mine = [e for e in episodes if e["method"] == "geoaac"]
    control = [e for e in episodes if e["method"] == "shuffled[of=geoaac]"]
    assert len(mine) == len(control) == 3
    assert [e["seed"] for e in mine] == [e["seed"] for e in control]  # paired
    counts = parse_horizon_counts(format_horizon_counts(h for e in mine for h in e["horizons"]))
    for e in control:
        assert set(e["horizons"]) <= set(counts)
        assert e["diagnostics"]["draw"] == [
            round(uniform(e["seed"], j), 4) for j in range(len(e["horizons"]))
        ]
    resolved = control_selectors(spec, {(e["task"], e["method"], e["episode"]): e for e in mine})
    assert resolved == {
        (
            TASK,
            "shuffled[of=geoaac]",
        ): f"shuffled[of=geoaac,horizons={format_horizon_counts(h for e in mine for h in e['horizons'])}]"
    }
    again = run_sweep(spec, tmp_path / "again", block_size=2)
    strip = lambda es: [{k: v for k, v in e.items() if k not in TIMING_FIELDS} for e in es]  # noqa: E731
    assert strip(again) == strip(episodes)


def test_a_sweep_fills_the_control_of_a_configured_method(checkpoint, tmp_path):
    method = "geoaac[alpha=16.0,k_min=4]"
    spec = SweepSpec(
        str(checkpoint), [TASK], [method, f"shuffled[of={method}]"], episodes=2, seed=4,
        num_envs=2, max_episode_steps=40,
    )  # fmt: skip
    episodes = run_sweep(spec, tmp_path / "run", block_size=2)
    control = [e for e in episodes if e["method"] == f"shuffled[of={method}]"]
    mine = [h for e in episodes if e["method"] == method for h in e["horizons"]]
    assert len(control) == 2 and mine
    assert {h for e in control for h in e["horizons"]} <= set(mine)


def test_a_control_of_a_method_outside_the_sweep_is_refused(checkpoint):
    with pytest.raises(ValueError, match="draws the horizons of 'sa', which is not a selector"):
        SweepSpec(str(checkpoint), [TASK], ["geoaac", "shuffled[of=sa]"], episodes=1)


@pytest.mark.parametrize(
    "name", ["phase-reference", "shuffled[of=geoaac,horizons=4:1]", "geoaac-latency"]
)
def test_an_attached_selector_does_not_keep_its_env_alive(name):
    # A wrapper <-> selector cycle would keep every episode's simulator (C memory Python's
    # collector does not count) until a full collection: a study grew to 9 GB that way.
    import gc
    import weakref

    gc.disable()
    try:
        env = geoaac_gym.make("metaworld/push-v3", selector=name)
        env.reset(seed=0)
        simulator = weakref.ref(env.unwrapped)
        env.close()
        del env
        assert simulator() is None
    finally:
        gc.enable()
