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

The package: `network` (the rebuilt network and its input adapter), `state_dict`, `sb3`, `load` (which
reader a file needs) and `module`.

Every failure on bad input is a `CheckpointError` (a file: named, with the offending value) or a
`ModuleError` (a factory: named), never a traceback.
"""

from __future__ import annotations

from runtime.policy.foreign.load import load_policy_file
from runtime.policy.foreign.module import make_module, module_digest
from runtime.policy.foreign.network import Loaded, Preprocess, Recycled
from runtime.policy.foreign.sb3 import read_sb3_zip
from runtime.policy.foreign.state_dict import ARCH_LAYOUTS, read_state_dict

__all__ = ["ARCH_LAYOUTS", "Loaded", "Preprocess", "Recycled", "load_policy_file", "make_module", "module_digest",
           "read_sb3_zip", "read_state_dict"]
