"""Tests of the policy checkpoint format (``geoaac_gym.policies.checkpoint``).

Round trips are checked bit for bit; every error path asserts its message; a pickle disguised
as weights must be rejected without being executed; resuming from a training state must give
exactly the parameters of an uninterrupted run.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from geoaac_gym.policies import serialization
from geoaac_gym.policies.checkpoint import (
    CheckpointError,
    check_state_dict,
    load_checkpoint,
    load_training_state,
    read_checkpoint_config,
    save_checkpoint,
    save_training_state,
)

# --------------------------------------------------------------------------------------------
# Helpers


class _Net(nn.Module):
    """A small module with parameters, a buffer, an int buffer and a tied weight."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 4)
        self.norm = nn.BatchNorm1d(4)  # running_mean/var buffers + int64 num_batches_tracked
        self.out = nn.Linear(4, 4, bias=False)
        self.tied = nn.Linear(4, 4, bias=False)
        self.tied.weight = self.out.weight  # shared storage: safetensors alone would refuse
        self.register_buffer("scale", torch.tensor([0.5, 2.0]))


def _assert_same(a: Any, b: Any, where: str = "value") -> None:
    """Recursive equality that also compares types, and tensors bit for bit with dtypes."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        # Compare the bytes: NaN payloads and -0.0 must survive too.
        assert torch.equal(a.reshape(-1).view(torch.uint8), b.reshape(-1).view(torch.uint8)), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.tobytes() == b.tobytes(), where
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def _save_small(directory: Path, **kwargs: Any) -> dict[str, torch.Tensor]:
    state = {"a": torch.arange(6, dtype=torch.float32).reshape(2, 3), "b": torch.ones(4)}
    save_checkpoint(directory, state, policy_type="flow", config={"width": 3}, **kwargs)
    return state


def _rewrite_config(directory: Path, **changes: Any) -> None:
    doc = json.loads((directory / "config.json").read_text())
    doc.update(changes)
    (directory / "config.json").write_text(json.dumps(doc))


def _set_sha(directory: Path) -> None:
    """Record the current weights' sha256, so that parsing, not hashing, is what gets tested."""
    doc = json.loads((directory / "config.json").read_text())
    doc["weights"]["sha256"] = hashlib.sha256(
        (directory / "model.safetensors").read_bytes()
    ).hexdigest()
    (directory / "config.json").write_text(json.dumps(doc))


# --------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize(
    "dtype", [torch.float32, torch.float16, torch.bfloat16, torch.int64, torch.uint8, torch.bool]
)
def test_round_trip_is_bit_exact(tmp_path: Path, dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 7, generator=g) * 1e3
    special = torch.tensor([float("nan"), float("inf"), -0.0, 1e-30])
    state = {
        "x": x.to(dtype),
        "scalar": torch.tensor(3.25).to(dtype),
        "empty": torch.zeros(0, 3, dtype=dtype),
        "strided": x.to(dtype).t(),  # non-contiguous: saved contiguous
    }
    if dtype.is_floating_point:
        state["special"] = special.to(dtype)
    save_checkpoint(tmp_path, state, policy_type="flow", config={})
    loaded, _, _ = load_checkpoint(tmp_path)
    assert list(loaded) == list(state)
    for name in state:
        _assert_same(state[name].contiguous(), loaded[name], name)


def test_module_state_dict_round_trip_with_buffers_and_tied_weights(tmp_path: Path) -> None:
    net = _Net()
    net.norm(torch.randn(8, 4))  # move the running stats and num_batches_tracked off defaults
    net.train(False)
    state = net.state_dict()
    assert {"norm.running_mean", "norm.num_batches_tracked", "scale", "tied.weight"} <= set(state)
    save_checkpoint(tmp_path, state, policy_type="net", config={"hidden": 4})
    loaded, config, metadata = load_checkpoint(tmp_path, policy_type="net")
    _assert_same(dict(state), loaded, "state")
    fresh = _Net()
    check_state_dict(fresh.state_dict(), loaded, source=str(tmp_path))
    fresh.load_state_dict(loaded)
    x = torch.randn(2, 3)
    fresh.train(False)
    assert torch.equal(fresh.fc(x), net.fc(x))
    # The on-disk tensor list records dtypes and shapes.
    listed = json.loads((tmp_path / "config.json").read_text())["weights"]["tensors"]
    assert listed["norm.num_batches_tracked"] == {"dtype": "int64", "shape": []}
    assert listed["fc.weight"] == {"dtype": "float32", "shape": [4, 3]}


def test_config_and_metadata_round_trip(tmp_path: Path) -> None:
    config = {"hidden": [64, 64], "act": "gelu", "dropout": 0.1, "norm": None, "deep": {"x": True}}
    metadata = {
        "command": "geoaac-gym train --seed 3",
        "seed": 3,
        "big": 2**100,
        "results": {"success": 0.875, "per_task": [1.0, 0.75]},
        "unicode": "π ≈ 3.14",
    }
    save_checkpoint(tmp_path, {}, policy_type="flow", config=config, metadata=metadata)
    _, c, m = load_checkpoint(tmp_path, policy_type="flow")
    assert (c, m) == (config, metadata)
    doc = read_checkpoint_config(tmp_path)
    assert doc["format"] == "geoaac-gym-policy" and doc["format_version"] == 1
    assert doc["policy_type"] == "flow" and doc["weights"]["file"] == "model.safetensors"
    assert re.fullmatch(r"[0-9a-f]{64}", doc["weights"]["sha256"])


def test_metadata_defaults_to_empty_and_tuples_load_as_lists(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, {}, policy_type="flow", config={"shape": (2, 3)})
    _, config, metadata = load_checkpoint(tmp_path)
    assert config == {"shape": [2, 3]} and metadata == {}


def test_load_to_device_and_cpu_copies(tmp_path: Path) -> None:
    p = nn.Parameter(torch.ones(2, 2))
    save_checkpoint(tmp_path, {"p": p}, policy_type="flow", config={})
    loaded, _, _ = load_checkpoint(tmp_path, device=torch.device("cpu"))
    assert type(loaded["p"]) is torch.Tensor and not loaded["p"].requires_grad
    loaded["p"] += 1  # loaded tensors are writable, independent memory
    assert torch.equal(p.detach(), torch.ones(2, 2))


def test_overwrite_existing_checkpoint(tmp_path: Path) -> None:
    _save_small(tmp_path)
    save_checkpoint(tmp_path, {"z": torch.zeros(1)}, policy_type="other", config={"v": 2})
    state, config, _ = load_checkpoint(tmp_path, policy_type="other")
    assert list(state) == ["z"] and config == {"v": 2}
    # No temporary files are left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]


def test_failed_save_leaves_old_checkpoint_intact(tmp_path: Path) -> None:
    _save_small(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(CheckpointError, match="'a' is a str, not a torch.Tensor"):
        save_checkpoint(tmp_path, {"a": "not a tensor"}, policy_type="flow", config={})  # type: ignore[dict-item]
    with pytest.raises(CheckpointError, match=r"config\['x'\] is a numpy.float32, which is not"):
        save_checkpoint(tmp_path, {}, policy_type="flow", config={"x": np.float32(1)})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_save_creates_nested_directory(tmp_path: Path) -> None:
    target = tmp_path / "runs" / "a" / "ckpt"
    assert save_checkpoint(target, {}, policy_type="flow", config={}) == target
    load_checkpoint(target)


def test_interrupted_save_is_reported_incomplete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crash after the weights but before config.json leaves no loadable mix."""
    _save_small(tmp_path)
    calls = []

    def crash_on_config(path: Any, data: bytes) -> Path:
        calls.append(Path(path).name)
        if Path(path).name == "config.json":
            raise KeyboardInterrupt
        return real(path, data)

    real = serialization.atomic_write_bytes
    monkeypatch.setattr(serialization, "atomic_write_bytes", crash_on_config)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, {"new": torch.zeros(2)}, policy_type="flow", config={})
    assert calls == ["model.safetensors", "config.json"]  # weights first, config last
    with pytest.raises(CheckpointError, match="incomplete: missing config.json"):
        load_checkpoint(tmp_path)


# --------------------------------------------------------------------------------------------
# Load errors


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"checkpoint directory .*nope does not exist"):
        load_checkpoint(tmp_path / "nope")


def test_path_is_a_file(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(CheckpointError, match="is not a directory"):
        load_checkpoint(tmp_path / "f")
    with pytest.raises(CheckpointError, match="exists and is not a directory"):
        save_checkpoint(tmp_path / "f", {}, policy_type="flow", config={})


def test_missing_weights(tmp_path: Path) -> None:
    _save_small(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"incomplete: missing model\.safetensors") as err:
        load_checkpoint(tmp_path)
    assert str(tmp_path) in str(err.value) and "config.json" not in str(err.value)


def test_missing_config(tmp_path: Path) -> None:
    _save_small(tmp_path)
    (tmp_path / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"incomplete: missing config\.json \("):
        load_checkpoint(tmp_path)


def test_empty_directory_names_both_files(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="missing config.json and model.safetensors"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("text", ["{not json", '{"format": NaN}', "", "\xff\xfe"])
def test_invalid_json(tmp_path: Path, text: str) -> None:
    _save_small(tmp_path)
    (tmp_path / "config.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(CheckpointError, match=r"config\.json is not valid JSON"):
        load_checkpoint(tmp_path)


def test_json_not_an_object(tmp_path: Path) -> None:
    _save_small(tmp_path)
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="expected a JSON object, found list"):
        load_checkpoint(tmp_path)


def test_wrong_format(tmp_path: Path) -> None:
    _save_small(tmp_path)
    _rewrite_config(tmp_path, format="huggingface")
    with pytest.raises(
        CheckpointError,
        match="not a geoaac-gym policy checkpoint: format is 'huggingface', expected 'geoaac-gym-policy'",
    ):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("version", [2, 0, "1", True, None])
def test_unsupported_format_version(tmp_path: Path, version: Any) -> None:
    _save_small(tmp_path)
    _rewrite_config(tmp_path, format_version=version)
    with pytest.raises(
        CheckpointError,
        match=re.escape(f"format_version {version!r} is not supported (supported: 1)"),
    ):
        load_checkpoint(tmp_path)


def test_wrong_policy_type(tmp_path: Path) -> None:
    _save_small(tmp_path)
    with pytest.raises(CheckpointError, match="holds a 'flow' policy, expected 'diffusion'"):
        load_checkpoint(tmp_path, policy_type="diffusion")
    load_checkpoint(tmp_path, policy_type="flow")
    load_checkpoint(tmp_path)  # not checked when not given


def test_weights_file_name_is_fixed(tmp_path: Path) -> None:
    """config.json cannot point the loader at another file (e.g. ../../something)."""
    _save_small(tmp_path)
    doc = json.loads((tmp_path / "config.json").read_text())
    doc["weights"]["file"] = "../elsewhere.safetensors"
    (tmp_path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="weights.file is '../elsewhere.safetensors'"):
        load_checkpoint(tmp_path)


def test_sha_mismatch_after_flipping_one_byte(tmp_path: Path) -> None:
    _save_small(tmp_path)
    weights = tmp_path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # inside the tensor data: still a well-formed safetensors file
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="the file was modified or is corrupted") as err:
        load_checkpoint(tmp_path)
    assert "model.safetensors: sha256" in str(err.value)


def test_truncated_weights_with_matching_sha_hits_the_parser(tmp_path: Path) -> None:
    _save_small(tmp_path)
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-5])
    with pytest.raises(CheckpointError, match="modified or is corrupted"):
        load_checkpoint(tmp_path)
    _set_sha(tmp_path)
    with pytest.raises(
        CheckpointError, match=r"model\.safetensors is not a valid safetensors file"
    ) as err:
        load_checkpoint(tmp_path)
    assert isinstance(err.value.__cause__, Exception)  # safetensors' own error is chained
    assert "incomplete metadata" in str(err.value)  # and quoted


@pytest.mark.parametrize(
    "content", [b"", b"\x01", b"\xff" * 8 + b"{}", b"\x02\x00\x00\x00\x00\x00\x00\x00{]"]
)
def test_garbage_weights(tmp_path: Path, content: bytes) -> None:
    _save_small(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(content)
    _set_sha(tmp_path)
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_checkpoint(tmp_path)


def test_tensor_list_mismatch_with_config(tmp_path: Path) -> None:
    _save_small(tmp_path)
    doc = json.loads((tmp_path / "config.json").read_text())
    listed = doc["weights"]["tensors"]
    listed["a"]["shape"] = [3, 2]
    listed["b"]["dtype"] = "float16"
    listed["ghost"] = {"dtype": "float32", "shape": [1]}
    (tmp_path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(
        CheckpointError, match="does not match the tensor list in config.json"
    ) as err:
        load_checkpoint(tmp_path)
    msg = str(err.value)
    assert "listed in config.json but absent from the file: ghost" in msg
    assert "a: config.json lists float32 [3, 2], the file has float32 [2, 3]" in msg
    assert "b: config.json lists float16 [4], the file has float32 [4]" in msg


def test_tensor_in_file_but_not_listed(tmp_path: Path) -> None:
    _save_small(tmp_path)
    doc = json.loads((tmp_path / "config.json").read_text())
    del doc["weights"]["tensors"]["b"]
    (tmp_path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="in the file but not listed in config.json: b"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("config", [1], "'config' must be a JSON object"),
        ("metadata", None, "'metadata' must be a JSON object"),
        ("policy_type", 3, "policy_type must be a str"),
        ("weights", {"file": "model.safetensors", "sha256": "xyz"}, "weights.sha256 must be 64"),
    ],
)
def test_malformed_config_fields(tmp_path: Path, field: str, value: Any, message: str) -> None:
    _save_small(tmp_path)
    _rewrite_config(tmp_path, **{field: value})
    with pytest.raises(CheckpointError, match=re.escape(message)):
        load_checkpoint(tmp_path)


def test_malformed_tensor_spec(tmp_path: Path) -> None:
    _save_small(tmp_path)
    doc = json.loads((tmp_path / "config.json").read_text())
    doc["weights"]["tensors"]["a"] = {"dtype": "float32", "shape": [-1]}
    (tmp_path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"weights.tensors\['a'\] must be"):
        load_checkpoint(tmp_path)


class _Exploit:
    """Unpickling this creates the marker file: the proof that a loader ran pickle."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


@pytest.mark.parametrize("writer", ["torch.save", "pickle"])
def test_pickle_disguised_as_weights_is_not_executed(tmp_path: Path, writer: str) -> None:
    ckpt_dir = tmp_path / "ckpt"
    _save_small(ckpt_dir)
    marker = tmp_path / "pwned"
    weights = ckpt_dir / "model.safetensors"
    if writer == "torch.save":
        torch.save({"a": _Exploit(marker)}, weights)
    else:
        weights.write_bytes(pickle.dumps({"a": _Exploit(marker)}))
    for update_sha in (False, True):  # rejected by the hash, then by the parser
        if update_sha:
            _set_sha(ckpt_dir)
        with pytest.raises(
            CheckpointError, match="modified or is corrupted|not a valid safetensors"
        ):
            load_checkpoint(ckpt_dir)
        assert not marker.exists()
    # The payload is live: an unpickling loader would have created the marker.
    if writer == "torch.save":
        # (a copy: torch.load hands files named *.safetensors to safetensors itself)
        payload = tmp_path / "payload.pt"
        payload.write_bytes(weights.read_bytes())
        torch.load(payload, weights_only=False)
    else:
        pickle.loads(weights.read_bytes())  # noqa: S301 - deliberately, to prove the payload works
    assert marker.exists()


def test_pickle_disguised_as_training_state_is_not_executed(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    state = save_training_state(tmp_path / "s", step=0, optimizer_state={})
    tensors = state / "training_state.safetensors"
    torch.save({"step": _Exploit(marker)}, tensors)
    doc = json.loads((state / "training_state.json").read_text())
    doc["tensors"]["sha256"] = hashlib.sha256(tensors.read_bytes()).hexdigest()
    (state / "training_state.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_training_state(state)
    assert not marker.exists()
    torch.save({"step": _Exploit(marker)}, tmp_path / "file")  # a file: never opened as one
    with pytest.raises(CheckpointError, match="is a file, not a training-state directory"):
        load_training_state(tmp_path / "file")
    assert not marker.exists()


# --------------------------------------------------------------------------------------------
# Save errors


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (
            {"net": {"dims": np.array([1, 2])}},
            "config['net']['dims'] is a numpy.ndarray, which is not JSON; convert it to a Python value first (e.g. with .tolist())",
        ),
        (
            {"lr": np.float64(0.1)},
            "config['lr'] is a numpy.float64, which is not JSON; convert it to a Python value first (e.g. with .item())",
        ),
        ({"x": [1, np.int64(2)]}, "config['x'][1] is a numpy.int64"),
        (
            {"w": torch.ones(2)},
            "config['w'] is a torch.Tensor, which is not JSON; convert it to a Python value first (e.g. with .tolist())",
        ),
        (
            {"dev": torch.device("cpu")},
            "config['dev'] is a torch.device, which is not JSON; convert it to a Python value first (e.g. with str(...))",
        ),
        ({"path": Path("/x")}, "config['path'] has type PosixPath, which is not JSON"),
        (
            {"loss": float("nan")},
            "config['loss'] is nan, which is not JSON; store None or a string instead",
        ),
        ({"m": {1: "a"}}, "config['m'] has the key 1 of type int; JSON object keys must be str"),
        ({"s": {1, 2}}, "config['s'] has type set, which is not JSON"),
    ],
)
def test_non_json_config_rejected_with_key_path(tmp_path: Path, config: Any, message: str) -> None:
    with pytest.raises(CheckpointError, match=re.escape(message)):
        save_checkpoint(tmp_path / "c", {}, policy_type="flow", config=config)
    assert not (tmp_path / "c").exists()  # nothing written


def test_non_json_metadata_rejected_with_key_path(tmp_path: Path) -> None:
    with pytest.raises(
        CheckpointError, match=re.escape("metadata['results'][0] is a numpy.float32")
    ):
        save_checkpoint(
            tmp_path, {}, policy_type="flow", config={}, metadata={"results": [np.float32(1)]}
        )


def test_cyclic_config_rejected(tmp_path: Path) -> None:
    config: dict[str, Any] = {"a": []}
    config["a"].append(config)
    with pytest.raises(CheckpointError, match=re.escape("config['a'][0] contains itself")):
        save_checkpoint(tmp_path, {}, policy_type="flow", config=config)


def test_bad_state_dict_values(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="'a' is a list, not a torch.Tensor"):
        save_checkpoint(tmp_path, {"a": [1.0]}, policy_type="flow", config={})  # type: ignore[dict-item]
    with pytest.raises(CheckpointError, match="'__metadata__' is reserved"):
        save_checkpoint(tmp_path, {"__metadata__": torch.ones(1)}, policy_type="flow", config={})
    with pytest.raises(CheckpointError, match="only dense tensors"):
        save_checkpoint(tmp_path, {"s": torch.eye(2).to_sparse()}, policy_type="flow", config={})
    with pytest.raises(CheckpointError, match="policy_type must be a non-empty str"):
        save_checkpoint(tmp_path, {}, policy_type="", config={})


# --------------------------------------------------------------------------------------------
# check_state_dict


def test_check_state_dict_accepts_matching() -> None:
    net = _Net()
    assert check_state_dict(net.state_dict(), _Net().state_dict(), source="ckpt") is None
    # dtypes are not compared (load_state_dict casts); one changed shape is refused
    cast = {k: v.double() if v.is_floating_point() else v for k, v in net.state_dict().items()}
    assert check_state_dict(net.state_dict(), cast, source="ckpt") is None
    cast["scale"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=re.escape("scale: expected (2,) vs found (3,)")):
        check_state_dict(net.state_dict(), cast, source="ckpt")


def test_check_state_dict_reports_everything() -> None:
    expected = {"a": torch.zeros(2, 3), "b": torch.zeros(4), "c": torch.zeros(1)}
    loaded = {"a": torch.zeros(3, 3), "b": torch.zeros(4), "d": torch.zeros(1)}
    with pytest.raises(CheckpointError) as err:
        check_state_dict(expected, loaded, source="runs/x")
    assert str(err.value) == (
        "runs/x does not fit the model: missing keys: c; unexpected keys: d; "
        "shape mismatches: a: expected (2, 3) vs found (3, 3)"
    )


def test_check_state_dict_model_from_other_config(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, nn.Linear(3, 4).state_dict(), policy_type="lin", config={"out": 4})
    loaded, _, _ = load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=re.escape("weight: expected (5, 3) vs found (4, 3)")):
        check_state_dict(nn.Linear(3, 5).state_dict(), loaded, source=str(tmp_path))
    with pytest.raises(CheckpointError, match="missing keys: bias"):
        check_state_dict(nn.Linear(3, 4).state_dict(), {"weight": loaded["weight"]}, source="x")


def test_check_state_dict_bounds_long_lists() -> None:
    expected = {f"k{i}": torch.zeros(1) for i in range(25)}
    with pytest.raises(CheckpointError, match=re.escape("k19, ... (5 more)")):
        check_state_dict(expected, {}, source="x")


# --------------------------------------------------------------------------------------------
# Training state


def test_training_state_round_trip_of_rng_states_and_extras(tmp_path: Path) -> None:
    np_rng = np.random.default_rng(123)
    np_rng.random(3)
    mt = np.random.Generator(np.random.MT19937(5))
    py = random.Random(7)
    rng_state = {
        "torch": torch.get_rng_state(),  # a uint8 tensor: stored as one
        "numpy": np_rng.bit_generator.state,  # 128-bit ints
        "mt19937": mt.bit_generator.state,  # a uint32 array: stored as a list
        "python": py.getstate(),  # nested tuples: stored as lists
        "legacy": np.random.RandomState(3).get_state(legacy=False),
    }
    extra = {
        "best": float("inf"),
        "nan": float("nan"),
        "window": [0.5, 0.25],
        "np_scalar": np.float32(1.5),
        "big": -(2**130),
        "nested": {"a": [1, None, True, "x"]},
    }
    path = tmp_path / "state"
    assert (
        save_training_state(path, step=42, optimizer_state={}, rng_state=rng_state, extra=extra)
        == path
    )
    loaded = load_training_state(path)
    assert list(loaded) == ["step", "optimizer_state", "rng_state", "extra"]
    assert loaded["step"] == 42 and loaded["optimizer_state"] == {}
    assert sorted(p.name for p in path.iterdir()) == [
        "training_state.json", "training_state.safetensors"
    ]  # fmt: skip
    got = loaded["rng_state"]
    assert set(got) == set(rng_state)
    _assert_same(rng_state["torch"], got["torch"], "torch")
    assert got["numpy"] == rng_state["numpy"]
    assert math.isinf(loaded["extra"]["best"]) and math.isnan(loaded["extra"]["nan"])
    assert loaded["extra"]["np_scalar"] == 1.5 and type(loaded["extra"]["np_scalar"]) is float
    assert {k: loaded["extra"][k] for k in ("window", "big", "nested")} == {
        k: extra[k] for k in ("window", "big", "nested")
    }
    # The states really restore the generators.
    restored = np.random.default_rng()
    restored.bit_generator.state = got["numpy"]
    assert restored.random() == np_rng.random()
    mt_restored = np.random.Generator(np.random.MT19937())
    mt_restored.bit_generator.state = got["mt19937"]
    assert mt_restored.integers(0, 2**62) == mt.integers(0, 2**62)
    py_restored = random.Random()
    version, internal, gauss = got["python"]
    py_restored.setstate((version, tuple(internal), gauss))
    assert py_restored.random() == py.random()
    legacy = np.random.RandomState()
    legacy.set_state(got["legacy"])
    assert legacy.random() == np.random.RandomState(3).random()
    torch.set_rng_state(got["torch"])
    a = torch.rand(3)
    torch.set_rng_state(rng_state["torch"])
    assert torch.equal(a, torch.rand(3))


def test_training_state_extra_defaults_to_empty(tmp_path: Path) -> None:
    path = tmp_path / "s"
    save_training_state(path, step=0, optimizer_state={})
    assert load_training_state(path) == {
        "step": 0,
        "optimizer_state": {},
        "rng_state": {},
        "extra": {},
    }


def test_adamw_state_dict_round_trips_exactly(tmp_path: Path) -> None:
    model = nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, betas=(0.8, 0.99), weight_decay=0.1)
    for _ in range(3):
        opt.zero_grad()
        model(torch.randn(4, 3)).pow(2).sum().backward()
        opt.step()
    state = opt.state_dict()
    assert isinstance(state["state"][0]["step"], torch.Tensor)
    path = tmp_path / "opt"
    save_training_state(path, step=3, optimizer_state=state, rng_state={})
    loaded = load_training_state(path)["optimizer_state"]
    _assert_same(state, loaded, "optimizer_state")
    assert isinstance(loaded["param_groups"][0]["betas"], tuple)
    assert list(loaded["state"]) == [0, 1]  # int keys, as load_state_dict needs
    # LeRobot's layout: the tensors flat in one safetensors file, the rest in the JSON.
    from safetensors.torch import load_file

    names = sorted(load_file(path / "training_state.safetensors"))
    assert names == [
        f"optimizer.state.{i}.{k}" for i in (0, 1) for k in ("exp_avg", "exp_avg_sq", "step")
    ]
    doc = json.loads((path / "training_state.json").read_text())
    assert doc["format_version"] == 2 and doc["optimizer"]["param_groups"][0]["betas"] == [
        0.8,
        0.99,
    ]
    fresh = torch.optim.AdamW(model.parameters(), lr=1e-2, betas=(0.8, 0.99), weight_decay=0.1)
    fresh.load_state_dict(loaded)
    _assert_same(state, fresh.state_dict(), "loaded into an optimizer")


def test_float_step_round_trips(tmp_path: Path) -> None:
    """Older torch (and some optimizers) keep ``step`` as a float: it must stay one."""
    state = {
        "state": {0: {"step": 5.0, "buf": torch.ones(2), "n": 3}},
        "param_groups": [{"lr": 0.1, "params": [0], "nesterov": False, "betas": (0.9, 0.9)}],
    }
    path = tmp_path / "opt"
    save_training_state(path, step=5, optimizer_state=state, rng_state={})
    _assert_same(state, load_training_state(path)["optimizer_state"])


def test_training_state_errors(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with pytest.raises(CheckpointError, match="training state file .* does not exist"):
        load_training_state(path)
    with pytest.raises(
        CheckpointError, match=re.escape("extra['f'] has type function, which is not JSON")
    ):
        save_training_state(path, step=0, optimizer_state={}, extra={"f": lambda: 0})
    with pytest.raises(CheckpointError, match=re.escape("extra has the key 1 of type int")):
        save_training_state(path, step=0, optimizer_state={}, extra={1: 0})
    with pytest.raises(CheckpointError, match="step must be an integer >= 0, got 1.0"):
        save_training_state(path, step=1.0, optimizer_state={})  # type: ignore[arg-type]
    with pytest.raises(CheckpointError, match="optimizer_state must be an optimizer.state_dict"):
        save_training_state(path, step=0, optimizer_state={"oops": 1})
    with pytest.raises(CheckpointError, match=r"rng_state\['g'\]\[0\] is a torch.Tensor"):
        save_training_state(path, step=0, optimizer_state={}, rng_state={"g": [torch.ones(1)]})
    assert not path.exists()  # nothing written by a refused save
    # A model checkpoint is not a training state.
    save_checkpoint(tmp_path / "c", {"a": torch.ones(1)}, policy_type="flow", config={})
    (tmp_path / "c" / "training_state.json").write_text(
        (tmp_path / "c" / "config.json").read_text()
    )
    with pytest.raises(
        CheckpointError, match="is not a geoaac-gym training state: format is 'geoaac-gym-policy'"
    ):
        load_training_state(tmp_path / "c")


def test_training_state_corruption_detected(tmp_path: Path) -> None:
    path = tmp_path / "s"
    save_training_state(path, step=1, optimizer_state={}, rng_state={"t": torch.zeros(8)})
    tensors = path / "training_state.safetensors"
    data = bytearray(tensors.read_bytes())
    data[-3] ^= 0x10
    tensors.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="the file was modified or is corrupted"):
        load_training_state(path)
    tensors.write_bytes(bytes(data[:-1]))
    _rewrite_training_state(path)
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_training_state(path)
    tensors.unlink()
    with pytest.raises(CheckpointError, match="is incomplete: missing training_state.safetensors"):
        load_training_state(path)


def test_an_interrupted_training_state_save_is_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save_training_state(tmp_path / "s", step=1, optimizer_state={})
    real = serialization.atomic_write_bytes

    def crash_on_json(target: Any, data: bytes) -> Path:
        if Path(target).name == "training_state.json":
            raise KeyboardInterrupt
        return real(target, data)

    monkeypatch.setattr(serialization, "atomic_write_bytes", crash_on_json)
    with pytest.raises(KeyboardInterrupt):
        save_training_state(path, step=2, optimizer_state={}, rng_state={"t": torch.ones(1)})
    with pytest.raises(CheckpointError, match="training state file .* does not exist"):
        load_training_state(path)  # the old JSON went first: no mix of old and new loads


def test_training_state_tensors_not_referenced(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    path = save_training_state(tmp_path / "s", step=1, optimizer_state={})
    save_file({"stray": torch.ones(1)}, path / "training_state.safetensors")
    _rewrite_training_state(path)
    with pytest.raises(
        CheckpointError, match="malformed training state: tensors not referenced: stray"
    ):
        load_training_state(path)


def _rewrite_training_state(path: Path, **changes: Any) -> None:
    """Change entries of a training state's JSON and re-pin the current tensors file."""
    doc = json.loads((path / "training_state.json").read_text())
    doc.update(changes)
    blob = (path / "training_state.safetensors").read_bytes()
    doc["tensors"]["sha256"] = hashlib.sha256(blob).hexdigest()
    (path / "training_state.json").write_text(json.dumps(doc))


_OPT = {"keys": ["buf"], "values": {}}


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format_version": 1}, "training-state format_version 1 is not supported (supported: 2)"),
        ({"step": -1}, "malformed training state: TypeError step is -1"),
        ({"optimizer": []}, "malformed training state: TypeError"),
        ({"rng": None}, "malformed training state: TypeError"),
        (
            {"tensors": {"file": "x.safetensors"}},
            "malformed training state: ValueError tensors.file",
        ),
        (
            {"optimizer": {"state": {"0": _OPT}, "param_groups": [], "tuple_keys": []}},
            "tensor 'optimizer.state.0.buf' is referenced but not in training_state.safetensors",
        ),
        (
            {"optimizer": {"state": {}, "param_groups": [{}], "tuple_keys": []}},
            "malformed training state: ValueError",
        ),
    ],
)
def test_training_state_malformed_json(
    tmp_path: Path, changes: dict[str, Any], message: str
) -> None:
    path = tmp_path / "s"
    save_training_state(path, step=1, optimizer_state={}, rng_state={"t": torch.zeros(2)})
    _rewrite_training_state(path, **changes)
    with pytest.raises(CheckpointError, match=re.escape(message)):
        load_training_state(path)
    (path / "training_state.json").write_text("{oops")
    with pytest.raises(CheckpointError, match="training_state.json is not valid JSON"):
        load_training_state(path)


# --------------------------------------------------------------------------------------------
# Resuming is bit-exact


def _train(
    model: nn.Module, opt: torch.optim.Optimizer, np_rng: np.random.Generator, steps: int
) -> None:
    """Steps whose data come from the global torch RNG and a NumPy generator (dropout too),
    so that resuming is exact only if the model, the optimizer and both RNGs are restored."""
    for _ in range(steps):
        x = torch.randn(8, 3)
        noise = torch.from_numpy(np_rng.standard_normal((8, 2)).astype(np.float32))
        y = x[:, :2] * 2.0 + 0.1 * noise
        loss = (nn.functional.dropout(model(x), p=0.2) - y).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _fresh(seed: int) -> tuple[nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    model = nn.Linear(3, 2)
    return model, torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.05)


def _params(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _save_all(
    tmp: Path, model: nn.Module, opt: torch.optim.Optimizer, np_rng: np.random.Generator, step: int
) -> None:
    save_checkpoint(
        tmp / "model", model.state_dict(), policy_type="linear", config={"in": 3, "out": 2}
    )
    save_training_state(
        tmp / "train",
        step=step,
        optimizer_state=opt.state_dict(),
        rng_state={"torch": torch.get_rng_state(), "numpy": np_rng.bit_generator.state},
        extra={"note": "resume test"},
    )


def _resume(
    tmp: Path, *, restore_optimizer: bool = True, restore_rng: bool = True
) -> tuple[nn.Module, torch.optim.Optimizer, np.random.Generator, int]:
    model, opt = _fresh(seed=999)  # different init and global RNG: everything must be loaded
    np_rng = np.random.default_rng(999)
    state, _, _ = load_checkpoint(tmp / "model", policy_type="linear")
    check_state_dict(model.state_dict(), state, source=str(tmp / "model"))
    model.load_state_dict(state)
    training = load_training_state(tmp / "train")
    if restore_optimizer:
        opt.load_state_dict(training["optimizer_state"])
    if restore_rng:
        torch.set_rng_state(training["rng_state"]["torch"])
        np_rng.bit_generator.state = training["rng_state"]["numpy"]
    return model, opt, np_rng, training["step"]


def _reference_run() -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, Any]]:
    """Uninterrupted: 10 steps, then 10 more (a save in between must not perturb anything)."""
    model, opt = _fresh(seed=0)
    np_rng = np.random.default_rng(0)
    _train(model, opt, np_rng, 10)
    at_10 = _params(model)
    _train(model, opt, np_rng, 10)
    return at_10, _params(model), opt.state_dict()


def test_resume_is_bit_exact(tmp_path: Path) -> None:
    ref_10, ref_20, ref_opt = _reference_run()

    model, opt = _fresh(seed=0)
    np_rng = np.random.default_rng(0)
    _train(model, opt, np_rng, 5)
    _save_all(tmp_path, model, opt, np_rng, step=5)
    del model, opt, np_rng

    model, opt, np_rng, step = _resume(tmp_path)
    assert step == 5
    _train(model, opt, np_rng, 5)
    _assert_same(ref_10, _params(model), "params at step 10")
    _train(model, opt, np_rng, 10)
    _assert_same(ref_20, _params(model), "params at step 20")
    _assert_same(ref_opt, opt.state_dict(), "optimizer state at step 20")


def test_resume_from_a_save_mid_run_is_bit_exact(tmp_path: Path) -> None:
    """Saving at step 10 and continuing from the files equals not stopping at all."""
    _, ref_20, _ = _reference_run()
    model, opt = _fresh(seed=0)
    np_rng = np.random.default_rng(0)
    _train(model, opt, np_rng, 10)
    _save_all(tmp_path, model, opt, np_rng, step=10)
    model, opt, np_rng, _ = _resume(tmp_path)
    _train(model, opt, np_rng, 10)
    _assert_same(ref_20, _params(model), "params at step 20")


@pytest.mark.parametrize("missing", ["optimizer", "rng"])
def test_resume_without_full_state_differs(tmp_path: Path, missing: str) -> None:
    """Control: the bit-exact comparison above does notice a state that was not restored."""
    _, ref_20, _ = _reference_run()
    model, opt = _fresh(seed=0)
    np_rng = np.random.default_rng(0)
    _train(model, opt, np_rng, 5)
    _save_all(tmp_path, model, opt, np_rng, step=5)
    model, opt, np_rng, _ = _resume(
        tmp_path, restore_optimizer=missing != "optimizer", restore_rng=missing != "rng"
    )
    _train(model, opt, np_rng, 15)
    assert not all(torch.equal(ref_20[k], v) for k, v in _params(model).items())
