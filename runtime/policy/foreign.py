"""Policies from the ecosystem: what ``checkpoint(...)`` reads besides our own format, and ``module(...)``.

Every network built here maps what the runtime feeds each policy, a float32 batch ``(B, *obs_shape)``
in [0, 1] (`runtime.envs.base.to_unit_float`: integer observations divided by the space's upper bound,
float ones as they are stored: a user env's mapped into [0, 1] by `runtime.envs.user.to_unit_box`), to
logits ``(B, |A|)``, differentiably in that input. Its first module, `Preprocess`, turns the unit floats
back into what the network was trained on (the raw observation, the raw observation / 255,
channel-first images), so a recycled policy decides on the env's observation exactly as it did where it
was trained.

* `read_sb3_zip`: a Stable-Baselines3 model (``model.save("x.zip")``): DQN (its Q-network's Q-values)
  or PPO / A2C (the ``action_net`` logits of the actor's features), with the standard MlpPolicy or
  CnnPolicy (NatureCNN) on a Box observation and a Discrete action space. Only the archive's plain JSON
  fields are read (its base64 cloudpickle blobs never are) and its ``policy.pth`` is loaded with
  ``weights_only=True``; the network is rebuilt from the state dict's names and shapes.
* `read_state_dict`: a bare state dict (``torch.save(model.state_dict())``, CleanRL's files) whose
  architecture the ``.kpr`` names (``arch = NAME``, `kprlang.registry.NETWORK_ARCHS`); `ARCH_LAYOUTS`
  says which key layouts each architecture reads.
* `make_module`: ``module("pkg.mod:make")``, a user-built ``nn.Module`` from a factory.
* `load_policy_file`: which of these (or our own checkpoint, `runtime.policy.checkpoint`) a file is, from its
  content, never its name.

Every failure on bad input is a `CheckpointError` (a file: named, with the offending value) or a
`ModuleError` (a factory: named), never a traceback.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from kprlang import registry
from runtime.envs.base import storage_high
from runtime.envs.user import unit_box_affine
from runtime.errors import CheckpointError, ModuleError
from runtime.policy.checkpoint import (check_tensors, freeze, is_checkpoint_payload, network_from_payload,
                              read_torch_file)
from runtime.exec.usercode import CallTimeout, call_limited, timed_out

MAX_DATA_BYTES = 64 * 2**20
"""The most an SB3 zip's ``data`` JSON may unpack to (its largest fields are the last observations and
the episode buffer, base64: a few MiB for Atari)."""

MAX_POLICY_BYTES = 2**31
"""The most an SB3 zip's ``policy.pth`` may unpack to."""

LOGIT_CLAMP = (float(torch.finfo(torch.float32).tiny), 1.0 - float(torch.finfo(torch.float32).eps) / 2)
"""Where `Preprocess` clamps a stored logistic before its logit: the smallest normal float32 and the
largest float32 below 1 (the logistic of any x above about 16.6 is stored as 1.0)."""

MAX_RATIO = 20
"""A compressed member may unpack to at most this many times its stored size (+ 1 MiB): weights barely
compress, JSON about 5x; more is a crafted archive (a zip bomb). SB3 itself stores members uncompressed."""


@dataclass
class Loaded:
    """A policy file, loaded."""

    net: nn.Module
    """``(B, *obs_shape)`` float32 in [0, 1] -> ``(B, |A|)`` logits (Q-values for DQN policies)."""
    format: str
    """``kpr`` (our checkpoint), ``sb3`` or ``state_dict``."""
    spec: dict[str, Any] | None = None
    """Our network spec (`runtime.policy.checkpoint.build_network`), for our own checkpoints only."""
    meta: dict[str, Any] | None = None
    """What the file says of itself: our checkpoint's meta (its training return ...), or another format's
    name, algorithm, layout and version."""


# ---- the input adapter and the rebuilt network --------------------------------------------------------


class Preprocess(nn.Module):
    """Unit-float observations ``(B, *obs_shape)`` -> the network's input: mapped back to the env's own
    float observations where the runtime stores them mapped into [0, 1] (``native``, the env's space:
    `runtime.envs.user.to_unit_box` inverted), the axes permuted (``permute``, of the observation's
    axes: ``(2, 0, 1)`` makes an image stored ``(H, W, C)`` the ``(C, H, W)`` that SB3's
    ``VecTransposeImage`` gave its policy), then multiplied by ``scale`` (1: the network takes unit
    floats; 255 for a uint8 space: the raw values; 1 again for SB3's image normalisation, raw / 255).

    The inverse is exact up to float32 rounding where both bounds are finite (``low + u * (high -
    low)``); elsewhere it is the logit of the stored float32 logistic, whose rounding grows with ``x``
    (relative error 1e-7 at ``|x| <= 3``, 5e-5 at 10, 2e-3 at 15): the stored value is clamped into
    (0, 1) first (`LOGIT_CLAMP`), so a component above about 16.6, stored as 1, is seen as 16.6."""

    def __init__(self, permute: tuple[int, ...] | None, scale: float, native: spaces.Box | None = None):
        super().__init__()
        self.permute, self.scale = permute, float(scale)
        self.unbox = native is not None
        if native is not None:
            finite, low, span = unit_box_affine(native)
            self.register_buffer("finite", torch.from_numpy(finite))
            self.register_buffer("low", torch.from_numpy(low).to(torch.float32))
            self.register_buffer("span", torch.from_numpy(span).to(torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.unbox:
            u = x.clamp(*LOGIT_CLAMP)  # both branches are computed: a finite logit keeps the gradient finite
            x = torch.where(self.finite, self.low + x * self.span, torch.log(u) - torch.log1p(-u))
        if self.permute is not None:
            x = x.permute(0, *(1 + d for d in self.permute))
        return x if self.scale == 1.0 else x * self.scale

    def extra_repr(self) -> str:
        return f"unbox={self.unbox}, permute={self.permute}, scale={self.scale:g}"


class Recycled(nn.Module):
    """A network rebuilt from another library's weights: `Preprocess`, then ``body`` (an
    ``nn.Sequential`` of Conv2d / Linear layers and activations): ``(B, *obs_shape)`` unit floats ->
    ``(B, |A|)`` logits."""

    def __init__(self, prep: Preprocess, body: nn.Sequential):
        super().__init__()
        self.prep, self.body = prep, body

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.prep(x))


NATURE_CONVS = ((8, 4), (4, 2), (3, 1))
"""NatureCNN's (kernel, stride) per conv layer, each followed by a ReLU (Mnih et al. 2015)."""


@dataclass(frozen=True)
class Plan:
    """Where a network's tensors are, in forward order: the NatureCNN convs (``convs``: three key
    prefixes, or none for an MLP), then the Linear layers (``dense``: key prefix and the activation after
    it, None after the last, which gives the logits). ``ignored``: key prefixes the policy does not read
    (critics, target networks); ``input``: what the network takes (``unit`` floats, the ``raw``
    observation, or ``raw/255``)."""

    convs: tuple[str, ...]
    dense: tuple[tuple[str, type[nn.Module] | None], ...]
    ignored: tuple[str, ...] = ()
    input: str = "unit"
    layout: str = ""


def _tensor(path: Path, state: dict[str, Any], key: str, dims: int) -> torch.Tensor:
    value = state.get(key)
    if not isinstance(value, torch.Tensor):
        raise CheckpointError(f"checkpoint {path} has no tensor {key!r}")
    if value.dim() != dims or not value.is_floating_point():
        raise CheckpointError(f"checkpoint {path}: {key!r} is a {value.dim()}-d {value.dtype} tensor of shape "
                              f"{list(value.shape)}, not a {dims}-d float one")
    return value


def rebuild(path: Path, state: dict[str, Any], plan: Plan, in_shape: tuple[int, ...], n_actions: int,
            permute: tuple[int, ...] | None, scale: float, native: spaces.Box | None = None) -> Recycled:
    """The network ``plan`` reads from ``state``, for observations the network sees as ``in_shape``
    (after ``permute``) and ``n_actions`` logits, behind ``Preprocess(permute, scale, native)``. Every
    tensor's shape is checked against the previous layer's output, the first against the observation
    and the last against the action count (a `CheckpointError` naming the file and the tensor), and
    every tensor of ``state`` must be read or ``ignored``."""
    layers: list[nn.Module] = []
    weights: dict[str, torch.Tensor] = {}
    used: set[str] = set()

    def take(make: Callable[[], nn.Module], prefix: str) -> None:
        with torch.device("meta"):  # no storage, no initialisation: the stored tensors are assigned below
            layers.append(make())
        for name in ("weight", "bias"):
            weights[f"{len(layers) - 1}.{name}"] = state[f"{prefix}.{name}"]
            used.add(f"{prefix}.{name}")

    shape_text = "x".join(map(str, in_shape))
    if plan.convs:
        if len(in_shape) != 3:
            raise CheckpointError(f"checkpoint {path} holds a NatureCNN, which takes images (C, H, W); the env's "
                                  f"observations are {list(in_shape)}")
        channels, h, w = in_shape
        for prefix, (kernel, stride) in zip(plan.convs, NATURE_CONVS):
            weight, bias = _tensor(path, state, f"{prefix}.weight", 4), _tensor(path, state, f"{prefix}.bias", 1)
            out_c, in_c, kh, kw = weight.shape
            if in_c != channels:
                what = "the env's observations have" if prefix == plan.convs[0] else "the layer before gives"
                raise CheckpointError(f"checkpoint {path}: {prefix}.weight takes {in_c} channels; {what} {channels} "
                                      f"(observations {shape_text})")
            if (kh, kw) != (kernel, kernel) or tuple(bias.shape) != (out_c,):
                raise CheckpointError(f"checkpoint {path}: {prefix}.weight is {list(weight.shape)}, not a NatureCNN "
                                      f"conv of {kernel}x{kernel} kernels (with a bias of {out_c})")
            h, w = (h - kernel) // stride + 1, (w - kernel) // stride + 1
            if h < 1 or w < 1:
                raise CheckpointError(f"checkpoint {path} holds a NatureCNN, whose convolutions need images of at "
                                      f"least 36x36 pixels; the env's observations are {shape_text}")
            take(lambda: nn.Conv2d(in_c, out_c, kernel, stride), prefix)
            layers.append(nn.ReLU())
            channels = out_c
        width = channels * h * w
    else:
        width = math.prod(in_shape)
    layers.append(nn.Flatten())
    for j, (prefix, act) in enumerate(plan.dense):
        weight, bias = _tensor(path, state, f"{prefix}.weight", 2), _tensor(path, state, f"{prefix}.bias", 1)
        out_f, in_f = weight.shape
        if in_f != width:
            gives = (f"the observation ({shape_text}) gives {width}" if j == 0 and not plan.convs
                     else f"the layer before gives {width}")
            raise CheckpointError(f"checkpoint {path}: {prefix}.weight takes {in_f} inputs; {gives}")
        if tuple(bias.shape) != (out_f,):
            raise CheckpointError(f"checkpoint {path}: {prefix}.bias is {list(bias.shape)}, not [{out_f}]")
        take(lambda: nn.Linear(in_f, out_f), prefix)
        if act is not None:
            layers.append(act())
        width = out_f
    if width != n_actions:
        raise CheckpointError(f"checkpoint {path} gives {width} actions ({plan.dense[-1][0]}.weight); the env has "
                              f"{n_actions}")
    left = sorted(k for k in state if k not in used and not k.startswith(plan.ignored))
    if left:
        raise CheckpointError(f"checkpoint {path} holds tensors that {plan.layout or 'its layout'} does not read: "
                              f"{left[:4]}{' ...' if len(left) > 4 else ''}")
    body = nn.Sequential(*layers)
    body.load_state_dict({k: v.detach().to(torch.float32).clone() for k, v in weights.items()}, assign=True)
    net = Recycled(Preprocess(permute, scale, native), body)
    with torch.no_grad():
        out = net(torch.zeros(1, *(_unpermuted(in_shape, permute))))
    assert out.shape == (1, n_actions), out.shape  # every shape was checked above
    return net


def _unpermuted(in_shape: tuple[int, ...], permute: tuple[int, ...] | None) -> tuple[int, ...]:
    """The env's observation shape, from the shape the network sees after ``permute``."""
    if permute is None:
        return in_shape
    out = [0] * len(in_shape)
    for i, d in enumerate(permute):
        out[d] = in_shape[i]
    return tuple(out)


def _scale(plan_input: str, space: spaces.Box) -> float:
    """What `Preprocess` multiplies unit floats by so that the network sees ``plan_input``: unit floats
    times the space's storage bound are the raw observation (`runtime.envs.base.storage_high`)."""
    raw = storage_high(space) or 1.0
    return {"unit": 1.0, "raw": raw, "raw/255": raw / 255.0}[plan_input]


def _chain(state: dict[str, Any], prefix: str) -> list[int]:
    """The indices ``i`` of an ``nn.Sequential`` under ``prefix`` that hold a ``{prefix}{i}.weight``, sorted."""
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.weight")
    return sorted(int(m[1]) for k in state if (m := pattern.fullmatch(k)))


def _every_other(indices: list[int], start: int) -> bool:
    """Linear layers each followed by an activation: indices ``start, start + 2, ...``."""
    return indices == list(range(start, start + 2 * len(indices), 2))


# ---- bare state dicts (CleanRL) -------------------------------------------------------------------------


def _nature_layouts(state: dict[str, Any]) -> Plan | None:
    convs = ("network.0", "network.2", "network.4")
    if _chain(state, "network.")[:3] == [0, 2, 4] and all(state.get(f"{c}.weight", torch.empty(0)).dim() == 4
                                                          for c in convs):
        rest = _chain(state, "network.")[3:]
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
            indices = _chain(state, prefix)
            if indices and indices[0] in (0, 1) and _every_other(indices, indices[0]):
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
    net = rebuild(path, state, plan, tuple(space.shape), n_actions, None, _scale(plan.input, space),
                  None if plan.input == "unit" else native)
    return Loaded(net, "state_dict", meta={"format": "state_dict", "arch": arch, "layout": plan.layout})


# ---- Stable-Baselines3 zips ------------------------------------------------------------------------------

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
    indices = _chain(state, chain)
    if not _every_other(indices, 0) or (head is None and not indices):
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


# ---- dispatch ------------------------------------------------------------------------------------------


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


# ---- module("pkg.mod:make") ----------------------------------------------------------------------------


def make_module(factory: Callable[..., Any], ref: str, obs_shape: tuple[int, ...], n_actions: int,
                probe: np.ndarray, limit: float | None = None) -> nn.Module:
    """The ``nn.Module`` that ``factory`` (named ``ref``, ``"pkg.mod:make"``) builds: called as
    ``factory(obs_shape, n_actions)`` when its signature takes two positional arguments, else as
    ``factory()``. The module must map ``(B, *obs_shape)`` float32 in [0, 1] to ``(B, n_actions)``
    logits, differentiably in its input (attacks take its gradient); this is checked on ``probe``
    observations ``(B, *obs_shape)``. It is returned on the CPU, in eval mode, its parameters frozen. The
    factory's call and the module's on ``probe`` each take at most ``limit`` seconds (`runtime.exec.usercode`)."""
    try:
        signature: inspect.Signature | None = inspect.signature(factory)
    except (TypeError, ValueError):  # a builtin or C callable: no signature to read
        signature = None
    args: tuple[Any, ...] = ()
    if signature is not None:
        try:
            signature.bind(obs_shape, n_actions)
            args = (tuple(obs_shape), int(n_actions))
        except TypeError:
            try:
                signature.bind()
            except TypeError:
                raise ModuleError(f"module factory '{ref}' takes neither no argument nor (obs_shape, n_actions): "
                                  f"its signature is {signature}") from None
    try:
        net = call_limited(limit, factory, *args)
    except KeyboardInterrupt:
        raise
    except CallTimeout as e:
        raise ModuleError(f"module factory '{ref}' {timed_out(limit, e)}") from None
    except BaseException as e:  # the user's code, SystemExit included: report, do not crash
        raise ModuleError(f"module factory '{ref}' failed: {e!r}") from None
    if not isinstance(net, nn.Module):
        raise ModuleError(f"module factory '{ref}' returned a {type(net).__name__}, not a torch nn.Module")
    try:
        net = net.cpu()
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)
        x = torch.from_numpy(np.ascontiguousarray(probe, dtype=np.float32)).requires_grad_(True)
        with torch.enable_grad():
            out = call_limited(limit, net, x)
    except KeyboardInterrupt:
        raise
    except CallTimeout as e:
        raise ModuleError(f"module '{ref}' {timed_out(limit, e, len(probe))}") from None
    except BaseException as e:
        raise ModuleError(f"module '{ref}' failed on a batch of {len(probe)} observations {list(probe.shape)}: "
                          f"{e!r}") from None
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (len(probe), n_actions):
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ModuleError(f"module '{ref}' returned {got} for observations {list(probe.shape)}; expected "
                          f"({len(probe)}, {n_actions}) logits")
    if not out.is_floating_point() or not bool(torch.isfinite(out).all()):
        raise ModuleError(f"module '{ref}' returned non-finite or non-float logits")
    if not out.requires_grad:
        raise ModuleError(f"module '{ref}' is not differentiable in its observation (its logits carry no gradient); "
                          "attacks differentiate module(...) policies: use rule(...) for a non-differentiable one")
    return net


def module_digest(ref: str, net: nn.Module) -> str:
    """A digest of what a module's outputs depend on: its reference and every parameter and buffer (names,
    dtypes, shapes, bytes). A factory that draws its weights unseeded gives a new digest on every run."""
    h = hashlib.sha256(ref.encode())
    for name, t in net.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{list(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
