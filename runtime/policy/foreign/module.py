"""``module("pkg.mod:make")``: a user-built ``nn.Module`` from a factory, called under the time limit."""

from __future__ import annotations

import hashlib
import inspect
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from runtime.errors import ModuleError
from runtime.exec.usercode import CallTimeout, call_limited, timed_out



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
