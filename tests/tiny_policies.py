"""Small untrained flow policies for tests (importable as ``tiny_policies``, see conftest.py)."""

from __future__ import annotations

from pathlib import Path

import torch

from geoaac_gym.policies import FlowMatchingPolicy, FlowPolicyConfig
from geoaac_gym.policies.modeling_flow import FlowActionHead


def random_policy(task: str = "metaworld/reach-v3", seed: int = 0) -> FlowMatchingPolicy:
    """A 1-block MetaWorld-shaped policy with random (not zero-initialised) weights.

    Its actions are far from zero, so episodes of different seeds differ — what tests of
    seeding and pairing need — and it is cheap enough for many short episodes.
    """
    torch.manual_seed(seed)
    config = FlowPolicyConfig(
        obs_dim=39,
        action_dim=4,
        tasks=(task,),
        d_model=16,
        num_layers=1,
        num_heads=2,
        obs_hidden=16,
    )
    model = FlowActionHead(config)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    return FlowMatchingPolicy(model)


def saved_random_policy(directory: Path, task: str = "metaworld/reach-v3") -> Path:
    """:func:`random_policy` saved as a checkpoint in ``directory`` (returned), for sweeps."""
    from geoaac_gym.policies import save_policy

    save_policy(random_policy(task), directory)
    return directory
