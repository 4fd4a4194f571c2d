"""Saving, loading and the bundled checkpoints of the reference flow policy.

A checkpoint is a directory with ``config.json`` and ``model.safetensors``
(:mod:`geoaac_gym.policies.checkpoint`: no pickle; a malformed file is a clear error).
Bundled checkpoints live in the package under ``policies/checkpoints/<name>/`` with a model
card (``README.md``); :func:`load` takes a bundled name or a directory.

``lerobot:DIR`` names a LeRobot policy saved with ``save_pretrained`` in ``DIR`` (config,
weights and processors), loaded as a :class:`~geoaac_gym.policies.lerobot_adapter.LeRobotPolicy`
(needs ``pip install "geoaac-gym[lerobot]"``); its fingerprint is the sha256 of all the
directory's files (:func:`directory_sha256`).

>>> "metaworld-mt10" in available()
True
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.policies.checkpoint import (
    CheckpointError,
    check_state_dict,
    load_checkpoint,
    save_checkpoint,
)
from geoaac_gym.policies.configuration_flow import FlowPolicyConfig

if TYPE_CHECKING:  # torch is imported when a policy is loaded, not with this module
    from geoaac_gym.policies.base import ChunkPolicy
    from geoaac_gym.policies.flow_network import FlowActionHead
    from geoaac_gym.policies.modeling_flow import FlowMatchingPolicy

__all__ = [
    "BUNDLED_DIR",
    "LEROBOT_PREFIX",
    "POLICY_TYPE",
    "available",
    "directory_files",
    "directory_sha256",
    "files_sha256",
    "fingerprint",
    "lerobot_directory",
    "load",
    "load_policy",
    "policy_name",
    "resolve_checkpoint",
    "save_policy",
]

#: The ``policy_type`` of the reference policy's checkpoints.
POLICY_TYPE = "flow-matching-dit"
#: Where the bundled checkpoints are installed.
BUNDLED_DIR = Path(__file__).resolve().parent / "checkpoints"
#: A policy argument ``lerobot:DIR`` is a LeRobot ``save_pretrained`` directory.
LEROBOT_PREFIX = "lerobot:"


def available() -> list[str]:
    """Names of the bundled checkpoints."""
    if not BUNDLED_DIR.is_dir():
        return []
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / "config.json").is_file())


def save_policy(
    policy: FlowMatchingPolicy | FlowActionHead,
    directory: str | os.PathLike,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Save a :class:`~geoaac_gym.policies.FlowMatchingPolicy` or its network (weights,
    normalisation statistics and config)."""
    model = getattr(policy, "model", policy)
    return save_checkpoint(
        directory,
        model.state_dict(),
        policy_type=POLICY_TYPE,
        config=model.config.to_dict(),
        metadata=metadata or {},
    )


def load_policy(
    directory: str | os.PathLike,
    *,
    task: str | None = None,
    seed: int = 0,
    device: Any = None,
) -> FlowMatchingPolicy:
    """The :class:`~geoaac_gym.policies.FlowMatchingPolicy` saved in ``directory``, on
    ``device`` (default the CPU).

    The policy's ``metadata`` attribute holds the checkpoint's metadata (training command,
    data, results).
    """
    from geoaac_gym.policies.flow_network import FlowActionHead
    from geoaac_gym.policies.modeling_flow import FlowMatchingPolicy

    state, config_dict, metadata = load_checkpoint(directory, policy_type=POLICY_TYPE)
    try:
        config = FlowPolicyConfig.from_dict(config_dict)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{Path(directory) / 'config.json'}: invalid model config: {exc}"
        ) from exc
    model = FlowActionHead(config)
    check_state_dict(model.state_dict(), state, source=str(directory))
    model.load_state_dict(state)
    policy = FlowMatchingPolicy(model, task=task, seed=seed, device=device)
    policy.metadata = metadata
    return policy


def policy_name(policy: str | os.PathLike) -> str:
    """A policy argument as it is recorded: a bundled name, a directory path or
    ``lerobot:DIR``, as a string."""
    if isinstance(policy, os.PathLike):
        policy = os.fspath(policy)
    if not isinstance(policy, str) or not policy:
        raise ValueError(
            f"policy must be a bundled name, a checkpoint directory or lerobot:DIR, got {policy!r}"
        )
    lerobot_directory(policy)  # "lerobot:" alone is refused here
    return policy


def lerobot_directory(name: str | os.PathLike) -> Path | None:
    """``DIR`` of a policy argument ``lerobot:DIR``; ``None`` for any other argument.

    >>> lerobot_directory("lerobot:/models/pi0"), lerobot_directory("metaworld-mt10")
    (PosixPath('/models/pi0'), None)
    """
    name_str = os.fspath(name)
    if not name_str.startswith(LEROBOT_PREFIX):
        return None
    directory = name_str[len(LEROBOT_PREFIX) :]
    if not directory:
        raise ValueError(
            "policy: lerobot: needs a directory, lerobot:DIR (a LeRobot save_pretrained folder)"
        )
    return Path(directory)


def resolve_checkpoint(name: str | os.PathLike) -> Path:
    """The checkpoint directory of a bundled policy name, of a directory path or of
    ``lerobot:DIR``.

    The one place a policy argument (``--policy``, ``load(name)``) is resolved: a bundled
    name wins over a directory of the same name.
    """
    lerobot = lerobot_directory(name)
    if lerobot is not None:
        if not (lerobot / "config.json").is_file():
            what = "has no config.json" if lerobot.is_dir() else "is not a directory"
            raise ValueError(
                f"policy {os.fspath(name)!r}: {str(lerobot)!r} {what}; lerobot:DIR takes a "
                "directory written by a LeRobot policy's save_pretrained"
            )
        return lerobot
    name_str = os.fspath(name)
    bundled = BUNDLED_DIR / name_str
    if (bundled / "config.json").is_file():
        return bundled
    path = Path(name_str)
    if path.is_dir():
        return path
    raise ValueError(
        f"policy: no bundled policy or checkpoint directory {name_str!r}; bundled: "
        f"{', '.join(available()) or 'none'} (a LeRobot policy: lerobot:DIR)"
    )


def directory_files(directory: str | os.PathLike) -> Iterator[Path]:
    """Every regular file under ``directory``, recursively, in sorted order of their
    POSIX paths relative to it."""
    root = Path(directory)
    files = [p for p in root.rglob("*") if p.is_file()]
    yield from sorted(files, key=lambda p: p.relative_to(root).as_posix())


def _digest(entries: Iterable[tuple[str, Iterable[bytes], int]]) -> str:
    """sha256 over (relative path, size, content) of each file, in the given order."""
    digest = hashlib.sha256()
    for name, chunks, size in entries:
        encoded = name.encode("utf-8")
        digest.update(len(encoded).to_bytes(8, "little") + encoded + size.to_bytes(8, "little"))
        for chunk in chunks:
            digest.update(chunk)
    return digest.hexdigest()


def _chunks(path: Path, size: int = 1 << 20) -> Iterator[bytes]:
    with path.open("rb") as file:
        while chunk := file.read(size):
            yield chunk


def directory_sha256(directory: str | os.PathLike) -> str:
    """sha256 of all files of ``directory`` (names and contents), read in chunks: the
    fingerprint of a ``lerobot:DIR`` policy. Equals :func:`files_sha256` of the same files."""
    root = Path(directory)
    return _digest(
        (p.relative_to(root).as_posix(), _chunks(p), p.stat().st_size)
        for p in directory_files(root)
    )


def files_sha256(files: Mapping[str, bytes]) -> str:
    """:func:`directory_sha256` of files held in memory: ``{relative POSIX path: bytes}``."""
    return _digest((name, (files[name],), len(files[name])) for name in sorted(files))


def fingerprint(name: str | os.PathLike) -> str:
    """sha256 of the checkpoint's ``config.json``, which pins its weights' sha256; for
    ``lerobot:DIR``, of all the directory's files (:func:`directory_sha256`)."""
    if lerobot_directory(name) is not None:
        return directory_sha256(resolve_checkpoint(name))
    return hashlib.sha256((resolve_checkpoint(name) / "config.json").read_bytes()).hexdigest()


def load(name: str | os.PathLike = "metaworld-mt10", **kwargs: Any) -> ChunkPolicy:
    """A bundled policy by name (see :func:`available`), a checkpoint directory, or
    ``lerobot:DIR`` (a :class:`~geoaac_gym.policies.lerobot_adapter.LeRobotPolicy`; ``kwargs``
    go to its ``from_pretrained``: ``device``, ``camera_map``, ``task``, ``seed``).

    >>> policy = load("metaworld-mt10")  # doctest: +SKIP
    >>> policy.predict(obs, task="metaworld/push-v3")  # doctest: +SKIP
    """
    directory = resolve_checkpoint(name)
    if lerobot_directory(name) is not None:
        from geoaac_gym.policies.lerobot_adapter import LeRobotPolicy

        return LeRobotPolicy.from_pretrained(directory, **kwargs)
    return load_policy(directory, **kwargs)
