"""ChunkPrediction / ChunkBatch / ActionLayout / Decision: validation, conversion, round trips."""

from __future__ import annotations

import re

import numpy as np
import pytest

from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.selectors import GeoAAC
from geoaac_gym.types import PREDICTION_FIELDS

H, D, T, N = 5, 4, 3, 6


def full_fields(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "actions": rng.normal(size=(H, D)),
        "velocities": rng.normal(size=(T, H, D)),
        "times": np.array([0.0, 0.25, 1.0]),
        "samples": rng.normal(size=(N, H, D)),
        "attention": rng.uniform(size=(H, H)),
        "noise": rng.normal(size=(H, D)),
    }


# --- ChunkPrediction -----------------------------------------------------------------------


def test_properties_and_float64_conversion():
    fields = full_fields()
    pred = ChunkPrediction(**{k: v.astype(np.float32) for k, v in fields.items()})
    assert (pred.horizon, pred.action_dim, pred.denoising_steps, pred.num_samples) == (H, D, T, N)
    for name in PREDICTION_FIELDS:
        assert getattr(pred, name).dtype == np.float64
    bare = ChunkPrediction([[1, 2], [3, 4]])  # nested lists of ints are fine
    assert bare.actions.dtype == np.float64 and bare.actions.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    assert bare.denoising_steps is None and bare.num_samples is None


def test_default_flow_times_are_t_over_T():
    pred = ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((4, H, D)))
    np.testing.assert_array_equal(pred.flow_times(), [0.0, 0.25, 0.5, 0.75])
    given = ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((3, H, D)), times=[1.0, 0.5, 0.0])
    np.testing.assert_array_equal(given.flow_times(), [1.0, 0.5, 0.0])
    with pytest.raises(ValueError, match="no velocity trace"):
        ChunkPrediction(np.zeros((H, D))).flow_times()


def test_dict_round_trip():
    fields = full_fields(1)
    pred = ChunkPrediction.from_dict(fields)
    out = pred.to_dict()
    assert list(out) == list(PREDICTION_FIELDS)
    for name, value in fields.items():
        np.testing.assert_array_equal(out[name], value)
    again = ChunkPrediction.from_dict(out)
    for name in PREDICTION_FIELDS:
        np.testing.assert_array_equal(getattr(again, name), getattr(pred, name))
    # Only the fields that are set; missing optional keys are None; a dtype cast on request.
    partial = ChunkPrediction.from_dict({"actions": fields["actions"]})
    assert partial.velocities is None and list(partial.to_dict()) == ["actions"]
    cast = pred.to_dict(dtype=np.float32)
    assert all(v.dtype == np.float32 for v in cast.values())


def test_unknown_dict_keys_are_rejected_by_name():
    with pytest.raises(ValueError, match=r"unknown prediction field\(s\) \['velocity'\]"):
        ChunkPrediction.from_dict({"actions": np.zeros((H, D)), "velocity": np.zeros((T, H, D))})
    with pytest.raises(ValueError, match="unknown prediction field"):
        ChunkBatch.from_dict({"actions": np.zeros((2, H, D)), "extra": 1})
    with pytest.raises(ValueError, match="expected a mapping"):
        ChunkPrediction.from_dict([np.zeros((H, D))])


def test_actions_are_required():
    with pytest.raises(
        ValueError, match=re.escape("actions is required: an array of shape (H, D)")
    ):
        ChunkPrediction(None)
    with pytest.raises(ValueError, match="actions is required"):
        ChunkPrediction.from_dict({"velocities": np.zeros((T, H, D))})


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"actions": np.zeros(H)}, "actions must have shape (H, D), got (5,)"),
        ({"actions": np.zeros((1, H, D))}, "actions must have shape (H, D), got (1, 5, 4)"),
        ({"actions": np.zeros((0, D))}, "actions must have H >= 1 and D >= 1, got shape (0, 4)"),
        (
            {"velocities": np.zeros((T, H + 1, D))},
            "velocities must have shape (T, H, D) (H=5, D=4), got (3, 6, 4)",
        ),
        (
            {"velocities": np.zeros((T, H, D - 1))},
            "velocities must have shape (T, H, D) (H=5, D=4), got (3, 5, 3)",
        ),
        (
            {"velocities": np.zeros((H, D))},
            "velocities must have shape (T, H, D) (H=5, D=4), got (5, 4)",
        ),
        ({"velocities": np.zeros((0, H, D))}, "velocities must not be empty, got shape (0, 5, 4)"),
        (
            {"velocities": np.zeros((T, H, D)), "times": np.arange(T + 1.0)},
            "times must have shape (T,) (T=3), got (4,)",
        ),
        (
            {"velocities": np.zeros((T, H, D)), "times": np.zeros((1, T))},
            "times must have shape (T,) (T=3), got (1, 3)",
        ),
        (
            {"samples": np.zeros((N, H - 1, D))},
            "samples must have shape (N, H, D) (H=5, D=4), got (6, 4, 4)",
        ),
        ({"samples": np.zeros((H, D))}, "samples must have shape (N, H, D) (H=5, D=4), got (5, 4)"),
        (
            {"attention": np.zeros((H, H - 1))},
            "attention must have shape (H, H) (H=5, H=5), got (5, 4)",
        ),
        (
            {"attention": np.zeros((2, H, H))},
            "attention must have shape (H, H) (H=5, H=5), got (2, 5, 5)",
        ),
    ],
)
def test_wrong_shapes_name_field_expected_and_got(fields, message):
    fields = {"actions": np.zeros((H, D)), **fields}
    with pytest.raises(ValueError, match=re.escape(message)):
        ChunkPrediction(**fields)


@pytest.mark.parametrize("field", PREDICTION_FIELDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_name_the_field(field, bad):
    fields = full_fields(2)
    fields["times"] = np.array([0.0, 0.5, 1.0])
    value = fields[field].copy()
    index = (1,) * value.ndim
    value[index] = bad
    fields[field] = value
    where = ", ".join("1" * value.ndim)
    with pytest.raises(
        ValueError, match=re.escape(f"{field} must be finite, but {field}[{where}] = {bad}")
    ):
        ChunkPrediction(**fields)


def test_non_numeric_input_names_the_field():
    with pytest.raises(ValueError, match="velocities must be a numeric array"):
        ChunkPrediction(np.zeros((H, D)), velocities="fast")


@pytest.mark.parametrize(
    "times",
    [[0.0, 0.5, 0.25], [1.0, 0.5, 0.75], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]],
)
def test_non_monotonic_times_are_rejected(times):
    with pytest.raises(
        ValueError, match="times must be strictly increasing .* or strictly decreasing"
    ):
        ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((3, H, D)), times=times)


def test_both_time_conventions_and_single_step_accepted():
    for times in ([0.0, 0.3, 1.0], [1.0, 0.7, 0.0], [-1.0, -2.0, -5.0]):
        ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((3, H, D)), times=times)
    one = ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((1, H, D)), times=[0.0])
    assert one.denoising_steps == 1


def test_times_without_velocities_rejected():
    with pytest.raises(ValueError, match="times were given without velocities"):
        ChunkPrediction(np.zeros((H, D)), times=[0.0, 1.0])


def test_negative_attention_rejected():
    attention = np.full((H, H), 0.2)
    attention[2, 3] = -1e-9
    with pytest.raises(ValueError, match="attention must be non-negative"):
        ChunkPrediction(np.zeros((H, D)), attention=attention)


def test_frozen():
    pred = ChunkPrediction(np.zeros((H, D)))
    with pytest.raises(AttributeError, match="cannot assign to field 'actions'"):
        pred.actions = np.ones((H, D))


# --- torch ---------------------------------------------------------------------------------


def test_torch_tensors_accepted_and_equal_to_numpy():
    torch = pytest.importorskip("torch")
    fields = full_fields(3)
    tensors = {k: torch.tensor(v, dtype=torch.float32) for k, v in fields.items()}
    tensors["velocities"].requires_grad_(True)  # with grad: detached, not an error
    pred = ChunkPrediction(**tensors)
    for name in PREDICTION_FIELDS:
        value = getattr(pred, name)
        assert isinstance(value, np.ndarray) and value.dtype == np.float64
        np.testing.assert_array_equal(value, fields[name].astype(np.float32).astype(np.float64))
    layout = ActionLayout(translation=(0, 1, 2))
    numpy_pred = ChunkPrediction(**{k: v.astype(np.float32) for k, v in fields.items()})
    a, b = GeoAAC().select(pred, layout), GeoAAC().select(numpy_pred, layout)
    assert a.horizon == b.horizon
    np.testing.assert_array_equal(a.diagnostics["profile"], b.diagnostics["profile"])


@pytest.mark.parametrize("dtype", ["float16", "bfloat16", "float64"])
def test_torch_low_precision_dtypes(dtype):
    # bfloat16 is the usual dtype of VLA policies (openpi, GR00T); NumPy has no bfloat16.
    torch = pytest.importorskip("torch")
    tensor = torch.full((H, D), 1.5, dtype=getattr(torch, dtype))
    pred = ChunkPrediction(tensor, velocities=tensor.expand(T, H, D))
    assert pred.actions.dtype == np.float64
    np.testing.assert_array_equal(pred.actions, np.full((H, D), 1.5))
    bad = tensor.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="actions must be finite"):
        ChunkPrediction(bad)


# --- ChunkBatch ----------------------------------------------------------------------------


def test_batch_from_predictions_and_indexing():
    preds = [ChunkPrediction(**full_fields(s)) for s in range(3)]
    batch = ChunkBatch.from_predictions(preds)
    assert len(batch) == 3 and batch.horizon == H
    assert batch.velocities.shape == (3, T, H, D) and batch.times.shape == (3, T)
    for i, pred in enumerate(preds):
        for name in PREDICTION_FIELDS:
            np.testing.assert_array_equal(getattr(batch[i], name), getattr(pred, name))


def test_batch_shared_times_broadcast_and_default():
    v = np.zeros((2, 4, H, D))
    batch = ChunkBatch(np.zeros((2, H, D)), velocities=v, times=[1.0, 0.75, 0.5, 0.25])
    assert batch.times.shape == (2, 4)
    np.testing.assert_array_equal(batch[1].times, [1.0, 0.75, 0.5, 0.25])
    np.testing.assert_array_equal(
        ChunkBatch(np.zeros((2, H, D)), velocities=v).flow_times(), [[0, 0.25, 0.5, 0.75]] * 2
    )
    # Per-row schedules may even use different conventions.
    ChunkBatch(np.zeros((2, H, D)), velocities=v, times=[[0, 0.1, 0.2, 0.3], [1, 0.9, 0.8, 0.7]])
    with pytest.raises(ValueError, match="times must be strictly"):
        ChunkBatch(
            np.zeros((2, H, D)), velocities=v, times=[[0, 0.1, 0.2, 0.3], [1, 0.9, 0.95, 0.7]]
        )


def test_batch_validation_errors():
    with pytest.raises(
        ValueError, match=re.escape("actions must have shape (B, H, D), got (5, 4)")
    ):
        ChunkBatch(np.zeros((H, D)))
    with pytest.raises(
        ValueError,
        match=re.escape(
            "velocities must have shape (B, T, H, D) (B=2, H=5, D=4), got (3, 3, 5, 4)"
        ),
    ):
        ChunkBatch(np.zeros((2, H, D)), velocities=np.zeros((3, T, H, D)))
    with pytest.raises(ValueError, match="at least one"):
        ChunkBatch.from_predictions([])
    a = ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((T, H, D)))
    with pytest.raises(ValueError, match="velocities is set on some predictions but not on others"):
        ChunkBatch.from_predictions([a, ChunkPrediction(np.zeros((H, D)))])
    b = ChunkPrediction(np.zeros((H, D)), velocities=np.zeros((T + 1, H, D)))
    with pytest.raises(ValueError, match="velocities differs in shape across the batch"):
        ChunkBatch.from_predictions([a, b])
    bad = np.zeros((2, T, H, D))
    bad[1, 2, 0, 3] = np.inf
    with pytest.raises(
        ValueError, match=re.escape("velocities must be finite, but velocities[1, 2, 0, 3] = inf")
    ):
        ChunkBatch(np.zeros((2, H, D)), velocities=bad)


# --- ActionLayout --------------------------------------------------------------------------


def test_layout_defaults_and_check():
    layout = ActionLayout()
    assert (layout.translation, layout.rotation, layout.gripper) == ((0, 1, 2), (), None)
    layout.check(3)
    full = ActionLayout(translation=[0, 1, 2], rotation=np.array([3, 4, 5]), gripper=np.int64(6))
    assert full.translation == (0, 1, 2) and full.rotation == (3, 4, 5) and full.gripper == 6
    full.check(7)
    assert ActionLayout(translation=()).max_index == -1


@pytest.mark.parametrize("rotation", [(3,), (3, 4), (3, 4, 5, 6)])
def test_rotation_must_be_zero_or_three_dims(rotation):
    with pytest.raises(
        ValueError, match=re.escape(f"rotation must hold 0 or 3 axis-angle indices, got {rotation}")
    ):
        ActionLayout(rotation=rotation)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"translation": (0, 1, 2), "gripper": 2},
        {"translation": (0, 1, 2), "rotation": (2, 3, 4)},
        {"translation": (0,), "rotation": (1, 2, 3), "gripper": 3},
    ],
)
def test_overlapping_indices_rejected(kwargs):
    with pytest.raises(ValueError, match="must not share indices"):
        ActionLayout(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"translation": (0, 0, 1)}, "translation has repeated indices"),
        ({"translation": (-1, 0)}, "translation must hold non-negative integer indices"),
        ({"translation": (0.5,)}, "translation must hold non-negative integer indices"),
        ({"translation": 3}, "translation must be a sequence of action indices"),
        ({"gripper": -1}, "gripper must be a non-negative index or None"),
        ({"gripper": 1.5}, "gripper must be a non-negative index or None"),
    ],
)
def test_bad_indices_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ActionLayout(**kwargs)


def test_out_of_range_index_for_D():
    layout = ActionLayout(translation=(0, 1, 2), gripper=3)
    layout.check(4)
    with pytest.raises(ValueError, match="layout index 3 is out of range for actions with D=3"):
        layout.check(3)
    rot = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5))
    with pytest.raises(ValueError, match="layout index 5 is out of range for actions with D=5"):
        rot.check(5)
    # Selectors check the layout against the prediction before anything else.
    pred = ChunkPrediction(np.zeros((H, 2)), velocities=np.zeros((T, H, 2)))
    with pytest.raises(ValueError, match="layout index 2 is out of range for actions with D=2"):
        GeoAAC().select(pred)


def test_layout_bounds():
    layout = ActionLayout(low=[-1, -1, -np.inf, 0], high=[1, 1, np.inf, 2])
    assert layout.low.dtype == np.float64
    layout.check(4)
    with pytest.raises(ValueError, match=re.escape("layout bounds must have shape (3,), got (4,)")):
        layout.check(3)
    with pytest.raises(ValueError, match="low and high must be given together"):
        ActionLayout(low=[-1, -1, -1])
    with pytest.raises(ValueError, match="low must not contain NaN"):
        ActionLayout(low=[-1, np.nan, -1], high=[1, 1, 1])
    with pytest.raises(ValueError, match="low must be below high"):
        ActionLayout(low=[-1, 1, -1], high=[1, 1, 1])
    with pytest.raises(ValueError, match=re.escape("low must have shape (D,), got (1, 3)")):
        ActionLayout(low=[[-1, -1, -1]], high=[1, 1, 1])
    with pytest.raises(ValueError, match="differ in shape"):
        ActionLayout(low=[-1, -1, -1], high=[1, 1, 1, 1])
    assert layout == ActionLayout(low=[-1, -1, -np.inf, 0], high=[1, 1, np.inf, 2])
    assert layout != ActionLayout(low=[-1, -1, -np.inf, 0], high=[1, 1, np.inf, 3])
    assert layout.with_bounds(None, None) == ActionLayout()


def test_layout_for_box():
    gymnasium = pytest.importorskip("gymnasium")
    space = gymnasium.spaces.Box(-2.0, 2.0, shape=(2,))
    layout = ActionLayout.for_box(space)
    assert layout.translation == (0, 1) and layout.gripper is None
    np.testing.assert_array_equal(layout.low, [-2.0, -2.0])
    assert ActionLayout.for_box(gymnasium.spaces.Box(-1.0, 1.0, shape=(7,))).translation == (
        0,
        1,
        2,
    )
    with pytest.raises(ValueError, match="expected a Box action space of shape"):
        ActionLayout.for_box(gymnasium.spaces.Discrete(3))


# --- Decision ------------------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [0, -1, 2.5, True, False, "3"])
def test_decision_rejects_bad_horizons(horizon):
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        Decision(horizon)


def test_decision_accepts_integer_like():
    d = Decision(np.int64(3))
    assert d.horizon == 3 and type(d.horizon) is int and d.diagnostics == {} and d.actions is None
    assert Decision(4.0).horizon == 4


def test_noise_field_is_checked():
    with pytest.raises(
        ValueError, match=r"noise must have shape \(H, D\) \(H=4, D=3\), got \(4, 2\)"
    ):
        ChunkPrediction(np.zeros((4, 3)), velocities=np.zeros((2, 4, 3)), noise=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="noise was given without velocities"):
        ChunkPrediction(np.zeros((4, 3)), noise=np.zeros((4, 3)))
    batch = ChunkBatch(
        np.zeros((2, 4, 3)), velocities=np.zeros((2, 5, 4, 3)), noise=np.ones((2, 4, 3))
    )
    np.testing.assert_array_equal(batch[1].noise, np.ones((4, 3)))
