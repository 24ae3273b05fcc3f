"""Which reader a ``checkpoint(...)`` file needs, from its content, never its name."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import torch
from gymnasium import spaces

from kprlang import registry
from runtime.errors import CheckpointError
from runtime.policy.checkpoint import (check_tensors, freeze, is_checkpoint_payload, network_from_payload,
                              read_torch_file)
from runtime.policy.foreign.network import Loaded
from runtime.policy.foreign.state_dict import read_state_dict
from runtime.policy.foreign.sb3 import read_sb3_zip


def _is_state_dict(payload: Any) -> bool:
    return isinstance(payload, dict) and bool(payload) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in payload.items())


def load_policy_file(path: str | Path, space: spaces.Box, n_actions: int, arch: str | None = None,
                     native: spaces.Box | None = None) -> Loaded:
    """The policy in ``path``, whatever it is (read from its content, never its suffix): our checkpoint
    (`runtime.policy.checkpoint`), a Stable-Baselines3 zip (`read_sb3_zip`), or a bare state dict read as
    ``arch`` (`read_state_dict`). ``space``: the observation space as the runtime stores it (its shape,
    dtype and bounds: what the runtime's unit floats are made of); ``native``: the env's own float
    space where the runtime stores it mapped into [0, 1] (a user env's, `runtime.envs.user.to_unit_box`),
    which a network trained elsewhere (SB3's, CleanRL's) was trained on: `Preprocess` maps the unit
    floats back to it. The network, on the CPU, in eval mode, its parameters frozen, maps
    ``(B, *space.shape)`` unit floats to ``(B, n_actions)`` logits. A `CheckpointError` naming the file
    for everything that does not fit."""
    path = Path(path)
    try:
        loaded = _load(path, space, n_actions, arch, native)
        freeze(loaded.net)
        return loaded
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError, OSError, EOFError,
            zipfile.BadZipFile, zipfile.LargeZipFile) as e:  # a malformed file this code did not foresee
        raise CheckpointError(f"checkpoint {path} cannot be read: {e!r}"[:2000]) from None


def _load(path: Path, space: spaces.Box, n_actions: int, arch: str | None, native: spaces.Box | None) -> Loaded:
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
        if {"data", "policy.pth"} <= set(names):
            if arch is not None:
                raise CheckpointError(f"checkpoint {path} is a Stable-Baselines3 model, which carries its own "
                                      f"architecture: drop arch = {arch}")
            return read_sb3_zip(path, space, n_actions, native)
        if not any(n == "data.pkl" or n.endswith("/data.pkl") for n in names):
            raise CheckpointError(f"checkpoint {path} is a zip archive, but neither a Stable-Baselines3 model "
                                  f"(members 'data' and 'policy.pth') nor a torch.save file; it holds "
                                  f"{sorted(names)[:5]}")
    payload = read_torch_file(path)
    if is_checkpoint_payload(payload):
        spec = payload["spec"]
        if arch is not None and spec.get("arch") != arch:
            raise CheckpointError(f"checkpoint {path} holds a {spec.get('arch')!r} network, not {arch!r}: drop arch "
                                  "(a kprc checkpoint carries its spec)")
        check_tensors(path, payload["state_dict"])
        net, spec, meta = network_from_payload(path, payload, list(space.shape), n_actions)
        return Loaded(net, "kpr", spec, meta)
    if _is_state_dict(payload):
        if arch is None:
            raise CheckpointError(f"checkpoint {path} is a bare state dict (tensors {sorted(payload)[:4]}) with no "
                                  f"architecture: name it, as in checkpoint(\"{path.name}\", arch = nature_cnn); "
                                  f"known: {', '.join(registry.NETWORK_ARCHS)}")
        check_tensors(path, payload)
        return read_state_dict(path, payload, arch, space, n_actions, native)
    raise CheckpointError(f"checkpoint {path} holds a {type(payload).__name__}: neither a kprc checkpoint "
                          "({'spec', 'state_dict', 'meta'}) nor a state dict of tensors")
