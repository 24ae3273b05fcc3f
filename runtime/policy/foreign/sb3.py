"""Stable-Baselines3 zips (``model.save("x.zip")``): only the archive's plain JSON fields are read, never its cloudpickle blobs, and ``policy.pth`` with ``weights_only=True``."""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from runtime.envs.base import storage_high
from runtime.errors import CheckpointError
from runtime.policy.checkpoint import (check_tensors, read_torch_file)
from runtime.policy.foreign.network import Loaded, Plan, every_other, layer_indices, rebuild


MAX_DATA_BYTES = 64 * 2**20
"""The most an SB3 zip's ``data`` JSON may unpack to (its largest fields are the last observations and
the episode buffer, base64: a few MiB for Atari)."""

MAX_POLICY_BYTES = 2**31
"""The most an SB3 zip's ``policy.pth`` may unpack to."""

MAX_RATIO = 20
"""A compressed member may unpack to at most this many times its stored size (+ 1 MiB): weights barely
compress, JSON about 5x; more is a crafted archive (a zip bomb). SB3 itself stores members uncompressed."""


_ACTIVATIONS: dict[str, type[nn.Module]] = {
    f"torch.nn.modules.activation.{a.__name__}": a
    for a in (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU, nn.Sigmoid, nn.Softplus, nn.SELU, nn.Mish)
}
"""The activations SB3's ``activation_fn`` may name (SB3 constructs them without arguments)."""

_IGNORED_KWARGS = frozenset({"ortho_init", "optimizer_class", "optimizer_kwargs", "log_std_init", "full_std",
                             "use_expln", "squash_output", "share_features_extractor"})
"""``policy_kwargs`` that do not change a Discrete policy's logits (sharing is read from the tensor names)."""


def _plain(item: Any) -> Any:
    """An SB3 ``data`` entry as plain JSON: a cloudpickled one is ``{":type:", ":serialized:", ...}``
    whose other keys are its readable fields (the blob itself is never decoded)."""
    if isinstance(item, dict):
        return {k: v for k, v in item.items() if k not in (":type:", ":serialized:")}
    return item


def _class_name(text: Any) -> str:
    """``"<class 'torch.nn.modules.activation.ReLU'>"`` -> ``"torch.nn.modules.activation.ReLU"``."""
    m = re.fullmatch(r"<class '([\w.]+)'>", str(text))
    return m[1] if m else str(text)


def _bounds(text: Any) -> np.ndarray | None:
    """A Box bound as SB3 records it (``str`` of the array), or None where numpy summarised it (``...``)."""
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        return np.array([float(t) for t in text.replace("[", " ").replace("]", " ").split()])
    except ValueError:
        return None


def _read_member(path: Path, archive: zipfile.ZipFile, name: str, limit: int) -> bytes:
    info = archive.getinfo(name)
    if info.file_size > limit or (info.compress_type != zipfile.ZIP_STORED
                                  and info.file_size > MAX_RATIO * info.compress_size + 2**20):
        raise CheckpointError(f"checkpoint {path}: member {name!r} unpacks to {info.file_size} bytes from "
                              f"{info.compress_size}: refused")
    return archive.read(name)


def _sb3_policy_plan(path: Path, state: dict[str, Any], kwargs: dict[str, Any]) -> tuple[Plan, str]:
    """Where the acting network's tensors are in an SB3 policy's state dict, and the algorithm family."""
    if any(k.startswith("q_net.") for k in state):
        family, extractor, chain, head, ignored = "dqn", "q_net.features_extractor", "q_net.q_net.", None, ("q_net_target.",)
        activation: type[nn.Module] = nn.ReLU
    elif "action_net.weight" in state:
        family, chain, head = "actor-critic", "mlp_extractor.policy_net.", "action_net"
        extractor = "pi_features_extractor" if any(k.startswith("pi_features_extractor.") for k in state) \
            else "features_extractor"
        ignored = ("value_net.", "mlp_extractor.value_net.", "vf_features_extractor.",
                   *(("features_extractor.",) if extractor != "features_extractor" else ()))
        activation = nn.Tanh
    else:
        raise CheckpointError(f"checkpoint {path} is a Stable-Baselines3 model, but not a DQN or PPO/A2C policy "
                              f"(its tensors: {sorted(state)[:6]})")
    unknown = sorted(set(kwargs) - _IGNORED_KWARGS - {"net_arch", "activation_fn", "normalize_images",
                                                      "features_extractor_class", "features_extractor_kwargs"})
    if unknown:
        raise CheckpointError(f"checkpoint {path}: policy_kwargs {unknown} may change the network, and kprc does "
                              "not rebuild them; load the policy as module(...) instead")
    if "activation_fn" in kwargs:
        name = _class_name(kwargs["activation_fn"])
        if name not in _ACTIVATIONS:
            raise CheckpointError(f"checkpoint {path}: activation_fn {name!r} is not one kprc rebuilds "
                                  f"({', '.join(a.rsplit('.', 1)[1] for a in _ACTIVATIONS)})")
        activation = _ACTIVATIONS[name]
    cnn = f"{extractor}.cnn.0.weight" in state
    if "features_extractor_class" in kwargs:
        name = _class_name(kwargs["features_extractor_class"]).rsplit(".", 1)[-1]
        if name not in ("NatureCNN", "FlattenExtractor") or (name == "NatureCNN") != cnn:
            raise CheckpointError(f"checkpoint {path}: features extractor {kwargs['features_extractor_class']!r} "
                                  "is not one kprc rebuilds (NatureCNN, FlattenExtractor); load it as module(...)")
    extras = sorted(k for k in state if k.startswith(extractor + ".")
                    and not re.fullmatch(re.escape(extractor) + r"\.(cnn\.[024]|linear\.0)\.(weight|bias)", k))
    if extras or (not cnn and any(k.startswith(extractor + ".") for k in state)):
        raise CheckpointError(f"checkpoint {path}: its features extractor is not a NatureCNN nor a flatten "
                              f"({(extras or sorted(k for k in state if k.startswith(extractor + '.')))[:4]})")
    indices = layer_indices(state, chain)
    if not every_other(indices, 0) or (head is None and not indices):
        raise CheckpointError(f"checkpoint {path}: {chain}* is not a chain of Linear layers and activations "
                              f"(indices {indices})")
    hidden = [f"{chain}{i}" for i in indices]
    if head is None:  # DQN: the chain's last Linear gives the Q-values
        dense = [(k, activation) for k in hidden[:-1]] + [(hidden[-1], None)]
    else:  # actor-critic: an activation after every policy_net layer, then action_net
        dense = [(k, activation) for k in hidden] + [(head, None)]
    widths = [int(state[f"{k}.weight"].shape[0]) for k in (hidden[:-1] if head is None else hidden)]
    arch = kwargs.get("net_arch")
    declared = arch.get("pi") if isinstance(arch, dict) else arch
    if declared is not None and list(declared) != widths:
        raise CheckpointError(f"checkpoint {path}: net_arch {arch!r} does not match its tensors (hidden widths "
                              f"{widths})")
    convs: tuple[str, ...] = ()
    if cnn:
        convs = tuple(f"{extractor}.cnn.{i}" for i in (0, 2, 4))
        dense = [(f"{extractor}.linear.0", nn.ReLU), *dense]
        fe_kwargs = kwargs.get("features_extractor_kwargs") or {}
        if not isinstance(fe_kwargs, dict) or set(fe_kwargs) - {"features_dim", "normalized_image"}:
            raise CheckpointError(f"checkpoint {path}: features_extractor_kwargs {fe_kwargs!r} are not NatureCNN's")
    return Plan(convs, tuple(dense), ignored, "sb3", f"SB3's {'DQN' if family == 'dqn' else 'ActorCritic'}"
                f"{'Cnn' if cnn else ''}Policy layout"), family


def _sb3_observation(path: Path, data: dict[str, Any], space: spaces.Box) -> tuple[tuple[int, ...] | None, bool]:
    """How the env's observation becomes the SB3 policy's: the permutation (None, or ``(2, 0, 1)`` for an
    image SB3 made channel-first) and whether SB3 divides it by 255 (its ``preprocess_obs``: a uint8
    Box of 3 axes bounded by 0 and 255 is an image, normalised when ``normalize_images``)."""
    obs = data.get("observation_space")
    if not isinstance(obs, dict) or "Box" not in str(obs.get(":type:", "")):
        raise CheckpointError(f"checkpoint {path}: its observation space is {_plain(obs)!r}; kprc recycles policies "
                              "of Box observations")
    obs = _plain(obs)
    try:
        shape = tuple(int(d) for d in (obs.get("_shape") or obs.get("shape")))
        dtype = np.dtype(str(obs.get("dtype")))
    except (TypeError, ValueError):
        raise CheckpointError(f"checkpoint {path}: its observation space records no shape and dtype") from None
    env = tuple(space.shape)
    if shape == env:
        permute = None
    elif len(env) == 3 and shape == (env[2], env[0], env[1]):
        permute = (2, 0, 1)  # SB3's VecTransposeImage made the env's (H, W, C) images (C, H, W)
    else:
        raise CheckpointError(f"checkpoint {path} takes observations of shape {list(shape)}; the env's are {list(env)}")
    if dtype != space.dtype:
        raise CheckpointError(f"checkpoint {path} takes {dtype} observations; the env's are {space.dtype}")
    low, high = _bounds(obs.get("low")), _bounds(obs.get("high"))
    low = space.low if low is None else low
    high = space.high if high is None else high
    image = len(shape) == 3 and dtype == np.uint8 and bool(np.all(low == 0)) and bool(np.all(high == 255))
    return permute, image


def read_sb3_zip(path: Path, space: spaces.Box, n_actions: int, native: spaces.Box | None = None) -> Loaded:
    """A Stable-Baselines3 ``.zip`` (DQN, PPO or A2C; MlpPolicy or CnnPolicy; Discrete actions) as a
    network ``(B, *space.shape)`` unit floats -> ``(B, n_actions)`` logits: the Q-values of a DQN, the
    ``action_net`` logits of an actor-critic (what ``predict(deterministic=True)`` takes the argmax of).

    Read: the ``data`` JSON's plain fields (the spaces' shape, dtype, bounds and ``n``, and
    ``policy_kwargs``: ``net_arch``, ``activation_fn``, ``normalize_images``, the features extractor),
    never a cloudpickle blob; ``policy.pth`` with ``weights_only=True``. The input is what SB3's
    ``preprocess_obs`` made of the raw observation (``/ 255`` for a normalised image) after its
    ``VecTransposeImage`` (channel-last images made channel-first); ``native``: see `load_policy_file`."""
    with zipfile.ZipFile(path) as archive:
        raw_data = _read_member(path, archive, "data", MAX_DATA_BYTES)
        raw_policy = _read_member(path, archive, "policy.pth", MAX_POLICY_BYTES)
        version = ""
        if "_stable_baselines3_version" in archive.namelist():
            version = _read_member(path, archive, "_stable_baselines3_version", 4096).decode("utf-8", "replace").strip()
    try:
        data = json.loads(raw_data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {path}: its 'data' member is not JSON ({e})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"checkpoint {path}: its 'data' member is not a JSON object")
    action = data.get("action_space")
    if not isinstance(action, dict) or "Discrete" not in str(action.get(":type:", "")) \
            or "MultiDiscrete" in str(action.get(":type:", "")):
        kind = action.get(":type:") if isinstance(action, dict) else action
        raise CheckpointError(f"checkpoint {path} acts in {kind!r}; kprc recycles policies of Discrete action spaces")
    try:
        n, start = int(str(action["n"])), int(str(action.get("start", 0)))
    except (KeyError, ValueError):
        raise CheckpointError(f"checkpoint {path}: its action space records no action count") from None
    if n != n_actions or start != 0:
        raise CheckpointError(f"checkpoint {path} takes {n} actions{f' numbered from {start}' if start else ''}; "
                              f"the env has {n_actions}{' numbered from 0' if start else ''}")
    kwargs = _plain(data.get("policy_kwargs") or {})
    if not isinstance(kwargs, dict):
        raise CheckpointError(f"checkpoint {path}: policy_kwargs {kwargs!r} is not a dict")
    permute, image = _sb3_observation(path, data, space if native is None else native)
    normalize = kwargs.get("normalize_images", True)
    if not isinstance(normalize, bool):
        raise CheckpointError(f"checkpoint {path}: normalize_images is {normalize!r}, not true or false")
    state = read_torch_file(path / "policy.pth", member=raw_policy)
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CheckpointError(f"checkpoint {path}: its policy.pth is not a state dict of tensors")
    check_tensors(path, state)
    plan, family = _sb3_policy_plan(path, state, kwargs)
    scale = (storage_high(space) or 1.0) / (255.0 if image and normalize else 1.0)
    shape = tuple(space.shape) if permute is None else tuple(space.shape[d] for d in permute)
    net = rebuild(path, state, plan, shape, n_actions, permute, scale, native)
    return Loaded(net, "sb3", meta={"format": "stable-baselines3", "sb3_version": version, "algorithm": family,
                                    "layout": plan.layout, "normalize_images": bool(image and normalize)})
