"""Policy networks from plain-data specs, and checkpoints that hold the spec beside the weights.

A network spec is JSON-able data naming an architecture; `build_network` turns it into a module that
maps an observation batch ``(B, *in_shape)`` (float32, values in [0, 1]) to action logits
``(B, n_actions)``:

* ``{"arch": "mlp", "in_shape": [13, 7, 7], "hidden": [128, 128], "n_actions": 4}``: flatten, then
  Linear + ReLU per hidden width, then Linear to the logits;
* ``{"arch": "nature_cnn", "in_shape": [4, 84, 84], "n_actions": 18}``: the Nature DQN network (Mnih et
  al., 2015): conv 32 8x8 stride 4, conv 64 4x4 stride 2, conv 64 3x3 stride 1, Linear 512, each with a
  ReLU, then Linear to the logits.

A checkpoint is ``{"format": version, "spec": spec, "state_dict": ..., "meta": meta}`` written with
`torch.save` and read back with ``torch.load(weights_only=True)``, so loading never runs pickled code;
fusion models use the same format with their constructor settings as the spec (`load_into`).
"""

from __future__ import annotations

import io
import math
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from kprlang.files import write_bytes_atomic
from runtime.exec.store import FORMAT_VERSION
from runtime.errors import CheckpointError


def _dense(width: int, hidden: list, n_actions: int) -> list[nn.Module]:
    """Linear + ReLU per hidden width, then Linear to the logits."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(width, int(h)), nn.ReLU()]
        width = int(h)
    return [*layers, nn.Linear(width, n_actions)]


def build_network(spec: dict[str, Any]) -> nn.Module:
    """The network a spec describes (see the module docstring); raises ValueError on a bad spec."""
    arch = spec.get("arch")
    try:
        in_shape = tuple(int(d) for d in spec["in_shape"])
        n_actions = int(spec["n_actions"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"network spec needs in_shape (list of ints) and n_actions (int): {spec!r}") from e
    if arch == "mlp":
        return nn.Sequential(nn.Flatten(), *_dense(math.prod(in_shape), spec.get("hidden", []), n_actions))
    if arch == "grid_cnn":
        if len(in_shape) != 3:
            raise ValueError(f"grid_cnn needs in_shape [planes, height, width], got {list(in_shape)}")
        channels = [int(c) for c in spec.get("channels", [32, 32])]
        layers = []
        width = in_shape[0]
        for c in channels:
            layers += [nn.Conv2d(width, c, kernel_size=3, padding=1), nn.ReLU()]
            width = c
        layers.append(nn.Flatten())
        return nn.Sequential(*layers, *_dense(width * in_shape[1] * in_shape[2], spec.get("hidden", [128]), n_actions))
    if arch == "nature_cnn":
        if len(in_shape) != 3:
            raise ValueError(f"nature_cnn needs in_shape [channels, height, width], got {list(in_shape)}")
        features = nn.Sequential(
            nn.Conv2d(in_shape[0], 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_features = features(torch.zeros(1, *in_shape)).shape[1]
        return nn.Sequential(features, nn.Linear(n_features, 512), nn.ReLU(), nn.Linear(512, n_actions))
    raise ValueError(f"unknown network arch {arch!r}; known: 'mlp', 'nature_cnn'")


def checkpoint_bytes(net: nn.Module, spec: dict[str, Any], meta: dict[str, Any] | None = None) -> bytes:
    """``{"format", "spec", "state_dict", "meta"}`` as `torch.save` writes it: the one checkpoint format
    of every network the runtime saves, policies and fusion models alike (published as artifacts by
    `runtime.exec.store.Artifact.publish`). ``meta`` must hold only plain data (str, numbers, lists, dicts, tensors)."""
    payload = {"format": FORMAT_VERSION, "spec": spec,
               "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()}, "meta": meta}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


def save_checkpoint(path: str | os.PathLike[str], net: nn.Module, spec: dict[str, Any], meta: dict[str, Any] | None = None) -> None:
    """Write `checkpoint_bytes` to ``path`` atomically (temp file in the same folder, then `os.replace`):
    a checkpoint file of one's own, for ``checkpoint("x.pt")``."""
    write_bytes_atomic(Path(path), checkpoint_bytes(net, spec, meta))


MAX_INFLATION = 2.0
"""A checkpoint's records may unpack to at most this many times the file's size (+ 1 MiB): `torch.save`
stores tensors uncompressed, so more means a crafted archive (a zip bomb)."""


def read_torch_file(path: str | os.PathLike[str], member: bytes | None = None) -> Any:
    """What a `torch.save` archive holds, read with ``weights_only=True`` (never unpickling code) after
    its unpacked size is bounded (`MAX_INFLATION`); ``member``: the archive's bytes, when it is itself a
    member of another archive (a Stable-Baselines3 zip's ``policy.pth``), ``path`` then only names it.
    A `CheckpointError` naming the file when it is missing, not a torch.save archive, inflated, holds
    pickled code, or cannot be read."""
    path = Path(path)
    if member is None and not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    source: Path | io.BytesIO = path if member is None else io.BytesIO(member)
    size = path.stat().st_size if member is None else len(member)
    try:
        with zipfile.ZipFile(source) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"checkpoint {path} cannot be read: not a torch.save archive ({e}); save it again "
                              "with torch.save({'spec': ..., 'state_dict': ..., 'meta': ...})") from None
    if unpacked > MAX_INFLATION * size + 2**20:
        raise CheckpointError(f"checkpoint {path} unpacks to {unpacked} bytes from {size}: refused (a torch.save "
                              "archive stores its tensors uncompressed)")
    if member is not None:
        source.seek(0)
    try:
        return torch.load(source, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError:
        raise CheckpointError(f"checkpoint {path} holds more than tensors and plain data, so it cannot be loaded "
                              "safely: kprc loads checkpoints with weights_only=True only and never runs their "
                              "pickled code; save the state dict and spec alone") from None
    except Exception as e:
        raise CheckpointError(f"checkpoint {path} cannot be read (truncated or damaged?): {e}") from None


def check_tensors(path: str | os.PathLike[str], state: dict[str, Any]) -> None:
    """A `CheckpointError` naming the file and the tensor when a tensor is a view larger than its storage
    (a broadcast, stride-0 tensor: a 2 KB file can hold a 10^10-element one, which any computation on it
    would allocate) or a floating-point weight is NaN or infinite."""
    for name, value in state.items():
        if not isinstance(value, torch.Tensor):
            continue
        if value.numel() * value.element_size() > value.untyped_storage().nbytes():
            raise CheckpointError(f"checkpoint {path}: tensor {name!r} of shape {list(value.shape)} is a view larger "
                                  "than its storage (a broadcast tensor): refused")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"checkpoint {path} has non-finite weights in {name!r}")


def is_checkpoint_payload(payload: Any) -> bool:
    """Whether a loaded torch file is our checkpoint format: ``{"spec": dict, "state_dict": dict, ...}``."""
    return isinstance(payload, dict) and {"spec", "state_dict"} <= payload.keys() \
        and isinstance(payload["spec"], dict) and isinstance(payload["state_dict"], dict)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's ``{"spec", "state_dict", "meta"}``, read with `read_torch_file` (bounded,
    ``weights_only=True``); a `CheckpointError` naming the file when it is missing, unreadable, inflated
    or not of that shape."""
    payload = read_torch_file(path)
    if not is_checkpoint_payload(payload):
        raise CheckpointError(f"checkpoint {Path(path)} is not a {{'spec', 'state_dict', 'meta'}} dict")
    check_tensors(path, payload["state_dict"])
    return payload


def load_into(path: str | os.PathLike[str], module: nn.Module, spec: dict[str, Any]) -> dict[str, Any] | None:
    """Load a checkpoint into ``module``, which the caller built from ``spec`` (a fusion model); the
    stored spec must be the same. Returns the checkpoint's meta."""
    payload = read_checkpoint(path)
    if payload["spec"] != spec:
        raise CheckpointError(f"checkpoint {path} was saved for {payload['spec']!r}, not {spec!r}")
    try:
        module.load_state_dict(payload["state_dict"])
    except (RuntimeError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path} does not fit its module: {e}") from e
    return payload.get("meta")


def freeze(net: nn.Module) -> nn.Module:
    """Eval mode, no parameter gradients: how every trained network is used once it is fitted."""
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


def load_checkpoint(path: str | os.PathLike[str], in_shape: list[int] | None = None, n_actions: int | None = None
                    ) -> tuple[nn.Module, dict[str, Any], dict[str, Any] | None]:
    """Read a policy checkpoint: returns (network on the CPU, spec, meta).

    Memory is bounded by the file, never by its spec: the spec is checked against the env's
    ``in_shape`` and ``n_actions`` (when given), then the network is built on the meta device (no
    storage) and its parameter shapes compared with the stored tensors before anything is allocated.
    Raises `CheckpointError` naming the file when it is missing, cannot be read with
    ``weights_only=True``, lacks the spec or state dict, or its weights do not fit its spec.
    """
    return network_from_payload(path, read_checkpoint(path), in_shape, n_actions)


def network_from_payload(path: str | os.PathLike[str], payload: dict[str, Any], in_shape: list[int] | None = None,
                         n_actions: int | None = None) -> tuple[nn.Module, dict[str, Any], dict[str, Any] | None]:
    """`load_checkpoint` of a checkpoint already read (`read_checkpoint`); ``path`` names it in errors."""
    spec, state = payload["spec"], payload["state_dict"]
    if in_shape is not None and (list(spec.get("in_shape") or []) != list(in_shape) or spec.get("n_actions") != n_actions):
        raise CheckpointError(f"checkpoint {path} takes observations {spec.get('in_shape')} and gives "
                              f"{spec.get('n_actions')} actions; the env has {list(in_shape)} and {n_actions}")
    try:
        with torch.device("meta"):
            shapes = {k: tuple(v.shape) for k, v in build_network(spec).state_dict().items()}
    except (ValueError, RuntimeError, TypeError, OverflowError) as e:
        raise CheckpointError(f"checkpoint {path}: bad network spec {spec!r}: {e}"[:2000]) from None
    stored = {k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}
    if stored != shapes:
        wrong = sorted(set(shapes) ^ set(stored)) or [k for k in shapes if shapes[k] != stored.get(k)]
        raise CheckpointError(f"checkpoint {path} does not fit its network spec {spec!r}: "
                              f"tensors {wrong[:4]} differ"[:2000])
    net = build_network(spec)
    net.load_state_dict(state)
    return net, spec, payload.get("meta")
