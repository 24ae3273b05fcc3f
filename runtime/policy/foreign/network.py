"""What every foreign policy becomes: a `Loaded` network behind its `Preprocess` input adapter (`Recycled`), rebuilt from a `Plan` of its layers."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from gymnasium import spaces
from torch import nn

from runtime.envs.base import storage_high
from runtime.envs.user import unit_box_affine
from runtime.errors import CheckpointError



LOGIT_CLAMP = (float(torch.finfo(torch.float32).tiny), 1.0 - float(torch.finfo(torch.float32).eps) / 2)
"""Where `Preprocess` clamps a stored logistic before its logit: the smallest normal float32 and the
largest float32 below 1 (the logistic of any x above about 16.6 is stored as 1.0)."""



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


def input_scale(plan_input: str, space: spaces.Box) -> float:
    """What `Preprocess` multiplies unit floats by so that the network sees ``plan_input``: unit floats
    times the space's storage bound are the raw observation (`runtime.envs.base.storage_high`)."""
    raw = storage_high(space) or 1.0
    return {"unit": 1.0, "raw": raw, "raw/255": raw / 255.0}[plan_input]


def layer_indices(state: dict[str, Any], prefix: str) -> list[int]:
    """The indices ``i`` of an ``nn.Sequential`` under ``prefix`` that hold a ``{prefix}{i}.weight``, sorted."""
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.weight")
    return sorted(int(m[1]) for k in state if (m := pattern.fullmatch(k)))


def every_other(indices: list[int], start: int) -> bool:
    """Linear layers each followed by an activation: indices ``start, start + 2, ...``."""
    return indices == list(range(start, start + 2 * len(indices), 2))
