"""Bare state dicts (``torch.save(model.state_dict())``, CleanRL's files): the key layouts each architecture of ``checkpoint(..., arch = NAME)`` reads (`ARCH_LAYOUTS`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import torch
from gymnasium import spaces
from torch import nn

from kprlang import registry
from runtime.errors import CheckpointError
from runtime.policy.foreign.network import Loaded, Plan, every_other, input_scale, layer_indices, rebuild


def _nature_layouts(state: dict[str, Any]) -> Plan | None:
    convs = ("network.0", "network.2", "network.4")
    if layer_indices(state, "network.")[:3] == [0, 2, 4] and all(state.get(f"{c}.weight", torch.empty(0)).dim() == 4
                                                          for c in convs):
        rest = layer_indices(state, "network.")[3:]
        if rest == [7, 9]:
            return Plan(convs, (("network.7", nn.ReLU), ("network.9", None)), (), "raw/255", "CleanRL's dqn_atari layout")
        if rest == [7] and "actor.weight" in state:
            return Plan(convs, (("network.7", nn.ReLU), ("actor", None)), ("critic.",), "raw/255",
                        "CleanRL's ppo_atari layout")
    if all(f"{k}.weight" in state for k in ("0.0", "0.2", "0.4", "1", "3")):
        return Plan(("0.0", "0.2", "0.4"), (("1", nn.ReLU), ("3", None)), (), "unit", "kprc's nature_cnn layout")
    return None


def _mlp_layouts(activation: type[nn.Module], prefixes: tuple[tuple[str, str, tuple[str, ...], str], ...]):
    """Linear layers ``{prefix}{i}`` each followed by ``activation`` but the last, from index 0 or 1 (a
    leading ``nn.Flatten``): per prefix, what the network takes, the prefixes it ignores, the layout's name."""
    def layouts(state: dict[str, Any]) -> Plan | None:
        for prefix, taken, ignored, layout in prefixes:
            indices = layer_indices(state, prefix)
            if indices and indices[0] in (0, 1) and every_other(indices, indices[0]):
                keys = [f"{prefix}{i}" for i in indices]
                dense = tuple((k, activation if i < len(keys) - 1 else None) for i, k in enumerate(keys))
                return Plan((), dense, ignored, taken, layout)
        return None
    return layouts


ARCH_LAYOUTS: dict[str, Callable[[dict[str, Any]], Plan | None]] = {
    "nature_cnn": _nature_layouts,
    "mlp": _mlp_layouts(nn.ReLU, (("network.", "raw", (), "CleanRL's dqn layout"),
                                  ("", "unit", (), "kprc's mlp layout"))),
    "tanh_mlp": _mlp_layouts(nn.Tanh, (("actor.", "raw", ("critic.",), "CleanRL's ppo layout"),)),
}
"""Per `kprlang.registry.NETWORK_ARCHS` name: the layouts it reads (`kprlang.registry.NetworkArch.layouts`
says them in words): the Plan of the first that fits the state dict's keys, or None."""


def read_state_dict(path: Path, state: dict[str, Any], arch: str, space: spaces.Box, n_actions: int,
                    native: spaces.Box | None = None) -> Loaded:
    """A bare state dict (``{name: tensor}``, as ``torch.save(model.state_dict())`` writes it) read as
    ``arch``. Shapes: the network takes ``(B, *space.shape)`` unit floats and gives ``(B, n_actions)``;
    CleanRL's networks take the raw observation (its Atari ones divide frames by 255 inside), which
    `Preprocess` restores (``native``: see `load_policy_file`)."""
    if arch not in ARCH_LAYOUTS:
        raise CheckpointError(f"checkpoint {path}: unknown architecture {arch!r}; known: {', '.join(ARCH_LAYOUTS)}")
    plan = ARCH_LAYOUTS[arch](state)
    if plan is None:
        layouts = "; ".join(registry.NETWORK_ARCHS[arch].layouts)
        found = sorted(state)[:6]
        raise CheckpointError(f"checkpoint {path} is not a {arch} state dict: its tensors {found} fit none of its "
                              f"layouts ({layouts})")
    net = rebuild(path, state, plan, tuple(space.shape), n_actions, None, input_scale(plan.input, space),
                  None if plan.input == "unit" else native)
    return Loaded(net, "state_dict", meta={"format": "state_dict", "arch": arch, "layout": plan.layout})
