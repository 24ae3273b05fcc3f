"""Policies from the ecosystem (issue 13, item 2): Stable-Baselines3 zips, CleanRL-style state dicts and
``module(...)`` factories, recycled through `runtime.policy.foreign` and `runtime.policy.bind`.

The SB3 models are trained here, briefly (a few hundred steps: what matters is that their weights are
not the initial ones, not that they are good), saved, and read back without SB3; the recycled network
must take SB3's own decisions, ``model.predict(obs, deterministic=True)``, on 1,000 observations.

Logit tolerance: the rebuilt network runs the same float32 operations on the same weights in the same
order as SB3, so on a plain observation the logits are bitwise equal (measured: 0.0). Two things may
move the last bits: an image SB3 made channel-first is permuted as a strided view where SB3 transposes
a numpy array, which may pick another conv kernel (measured 0 with one thread, 3e-8 with two), and
where SB3 does not normalise images the raw pixels are rebuilt as ``(x / 255) * 255``, one rounding per
pixel, through a CNN fed values up to 255 (measured 1.9e-6 on logits up to 1.7). ``rtol = atol = 1e-5``
covers both with a margin and still fails on any real difference (a missed / 255, a wrong activation
or a transposed image move logits by 1e-2 or more: `test_cnn_policies_see_images_as_sb3_does`).
"""

from __future__ import annotations

import io
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from conftest import ROOT, TINY, program_of
from kprlang import ir, registry
from runtime.attacks.fgsm import FGSM
from runtime.policy.bind import BindError, bind
from runtime.policy.foreign import ARCH_LAYOUTS, load_policy_file
from runtime.envs import GoalGridEnv
from runtime.envs.base import to_unit_float
from runtime.policy.checkpoint import CheckpointError, build_network, save_checkpoint

RTOL = ATOL = 1e-5
"""See the module docstring."""

N_OBS = 1000


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The models are tiny: intra-op threads only add contention (SB3's training took 50 s instead of 3 on
    a busy 2-core box)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---- environments and observations ------------------------------------------------------------------


class Frames(gymnasium.Env):
    """Random uint8 frames of ``shape`` (channel-first or channel-last); action 0 pays 1 when the frame's
    mean is above 127.5, any other action when it is not: something for a few SB3 updates to move towards."""

    def __init__(self, shape: tuple[int, ...], n_actions: int = 3):
        self.observation_space = gymnasium.spaces.Box(0, 255, shape, np.uint8)
        self.action_space = gymnasium.spaces.Discrete(n_actions)
        self._frame = np.zeros(shape, np.uint8)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._frame = self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)
        return self._frame, {}

    def step(self, action):
        bright = self._frame.mean() > 127.5
        reward = float((action == 0) == bright)
        self._t += 1
        self._frame = self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)
        return self._frame, reward, False, self._t >= 16, {}


def _rollout(env: gymnasium.Env, n: int, seed: int = 0) -> np.ndarray:
    """``(n, *obs_shape)`` observations of ``env`` under uniformly random actions, in its own dtype."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    while len(out) < n:
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            obs, _ = env.reset()
    return np.stack(out)


def _goalgrid() -> GoalGridEnv:
    return GoalGridEnv(size=5, max_steps=12)  # tests/data/tiny.kpr's gridworld


def _sb3_logits(model, obs: np.ndarray) -> torch.Tensor:
    """What SB3 takes the argmax of, on raw observations: DQN's Q-values, PPO's action_net logits
    (SB3's own path: preprocess, the actor's features extractor, the policy MLP, action_net)."""
    x = model.policy.obs_to_tensor(obs)[0]
    with torch.no_grad():
        if isinstance(model, DQN):
            return model.q_net(x)
        p = model.policy
        return p.action_net(p.mlp_extractor.forward_actor(BasePolicy.extract_features(p, x, p.pi_features_extractor)))


# ---- SB3 models, trained once for the module --------------------------------------------------------

SB3_CASES = {
    # name: (algorithm, policy, env factory, kwargs)
    "dqn_mlp_cartpole": (DQN, "MlpPolicy", lambda: gymnasium.make("CartPole-v1"),
                         dict(learning_starts=100, buffer_size=1000, train_freq=1)),
    "dqn_mlp_goalgrid_tanh": (DQN, "MlpPolicy", _goalgrid,
                              dict(learning_starts=100, buffer_size=1000, train_freq=1,
                                   policy_kwargs=dict(net_arch=[32], activation_fn=nn.Tanh))),
    "ppo_mlp_goalgrid": (PPO, "MlpPolicy", _goalgrid, dict(n_steps=128, batch_size=64, n_epochs=2)),
    "ppo_mlp_cartpole_relu_separate": (PPO, "MlpPolicy", lambda: gymnasium.make("CartPole-v1"),
                                       dict(n_steps=128, batch_size=64, n_epochs=2,
                                            policy_kwargs=dict(activation_fn=nn.ReLU, net_arch=dict(pi=[32, 16], vf=[8]),
                                                               share_features_extractor=False))),
    "dqn_cnn_chw": (DQN, "CnnPolicy", lambda: Frames((1, 36, 36)),
                    dict(learning_starts=32, buffer_size=200, train_freq=4, batch_size=16)),
    "ppo_cnn_hwc": (PPO, "CnnPolicy", lambda: Frames((40, 40, 3)), dict(n_steps=64, batch_size=32, n_epochs=1)),
    "ppo_cnn_unnormalised": (PPO, "CnnPolicy", lambda: Frames((36, 36, 1)),
                             dict(n_steps=64, batch_size=32, n_epochs=1,
                                  policy_kwargs=dict(normalize_images=False, share_features_extractor=False,
                                                     features_extractor_kwargs=dict(features_dim=64)))),
}
STEPS = {"dqn_mlp_cartpole": 600, "dqn_mlp_goalgrid_tanh": 400, "ppo_mlp_goalgrid": 256,
         "ppo_mlp_cartpole_relu_separate": 256, "dqn_cnn_chw": 96, "ppo_cnn_hwc": 64, "ppo_cnn_unnormalised": 64}


@pytest.fixture(scope="module")
def sb3(tmp_path_factory) -> dict[str, tuple[Path, object, gymnasium.Env]]:
    """Each case trained (seeded), saved to a zip, and the model as SB3 loads it back."""
    folder = tmp_path_factory.mktemp("sb3")
    out = {}
    for name, (algo, policy, make_env, kwargs) in SB3_CASES.items():
        env = make_env()
        model = algo(policy, env, seed=0, device="cpu", verbose=0, **kwargs)
        model.learn(STEPS[name])
        path = folder / f"{name}.zip"
        model.save(path)
        out[name] = (path, algo.load(path, device="cpu"), env)
    return out


@pytest.mark.parametrize("name", list(SB3_CASES))
def test_sb3_round_trip_takes_sb3s_actions_on_1000_observations(sb3, name):
    path, model, env = sb3[name]
    obs = _rollout(env, N_OBS)
    loaded = load_policy_file(path, env.observation_space, int(env.action_space.n))
    assert loaded.format == "sb3" and loaded.meta["algorithm"] == ("dqn" if name.startswith("dqn") else "actor-critic")
    with torch.no_grad():
        ours = loaded.net(to_unit_float(obs, env.observation_space))  # what the runtime feeds every policy
    actions, _ = model.predict(obs, deterministic=True)
    agree = int((ours.argmax(1).numpy() == actions).sum())
    diff = float((ours - _sb3_logits(model, obs)).abs().max())
    print(f"{name}: {agree}/{N_OBS} actions agree, max |logit difference| {diff:.3g}")
    assert agree == N_OBS
    torch.testing.assert_close(ours, _sb3_logits(model, obs), rtol=RTOL, atol=ATOL)


def test_cnn_policies_see_images_as_sb3_does(sb3):
    """uint8 frames: the runtime's unit floats are already SB3's `/ 255` (scale 1) unless SB3 was told
    not to normalise (then the raw pixels are restored, x 255); channel-last frames are permuted to the
    channel-first ones SB3's VecTransposeImage made. A network fed the frames the other way round
    decides differently: the checks above are not vacuous."""
    prep = {name: sb3[name][0] for name in ("dqn_cnn_chw", "ppo_cnn_hwc", "ppo_cnn_unnormalised")}
    nets = {name: load_policy_file(path, sb3[name][2].observation_space, 3).net for name, path in prep.items()}
    assert (nets["dqn_cnn_chw"].prep.permute, nets["dqn_cnn_chw"].prep.scale) == (None, 1.0)
    assert (nets["ppo_cnn_hwc"].prep.permute, nets["ppo_cnn_hwc"].prep.scale) == ((2, 0, 1), 1.0)
    assert (nets["ppo_cnn_unnormalised"].prep.permute, nets["ppo_cnn_unnormalised"].prep.scale) == ((2, 0, 1), 255.0)
    _, model, env = sb3["ppo_cnn_unnormalised"]
    obs = _rollout(env, 200)
    unit = to_unit_float(obs, env.observation_space)
    net = nets["ppo_cnn_unnormalised"]
    with torch.no_grad():
        right = net(unit)
        net.prep.scale = 1.0  # as if the / 255 were applied where SB3 applied none
        wrong = net(unit)
    assert torch.allclose(right, _sb3_logits(model, obs), rtol=RTOL, atol=ATOL)
    assert not torch.allclose(wrong, right, rtol=1e-2, atol=1e-2)


def test_sb3_zip_that_does_not_fit_the_env_names_the_file(sb3):
    path, _, env = sb3["dqn_mlp_cartpole"]
    with pytest.raises(CheckpointError, match=r"dqn_mlp_cartpole.zip takes observations of shape \[4\]; the env's are \[5\]"):
        load_policy_file(path, gymnasium.spaces.Box(-1, 1, (5,), np.float32), 2)
    with pytest.raises(CheckpointError, match=r"dqn_mlp_cartpole.zip takes 2 actions; the env has 3"):
        load_policy_file(path, env.observation_space, 3)
    with pytest.raises(CheckpointError, match=r"takes float32 observations; the env's are uint8"):
        load_policy_file(path, gymnasium.spaces.Box(0, 255, (4,), np.uint8), 2)
    with pytest.raises(CheckpointError, match=r"Stable-Baselines3 model, which carries its own architecture: drop arch"):
        load_policy_file(path, env.observation_space, 2, arch="mlp")
    cnn, _, frames = sb3["dqn_cnn_chw"]
    with pytest.raises(CheckpointError, match=r"dqn_cnn_chw.zip takes observations of shape \[1, 36, 36\]"):
        load_policy_file(cnn, gymnasium.spaces.Box(0, 255, (2, 36, 36), np.uint8), 3)


def _rewrite(src: Path, dst: Path, **members: bytes) -> Path:
    """A copy of the zip ``src`` with some members replaced."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            b.writestr(name, members.get(name.replace(".", "_"), a.read(name)))
    return dst


def test_bad_files_are_checkpoint_errors_naming_the_file(sb3, tmp_path):
    path, _, env = sb3["dqn_mlp_cartpole"]
    space, n = env.observation_space, 2
    marker = tmp_path / "PICKLE_RAN"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    cases: dict[str, str] = {}
    with zipfile.ZipFile(tmp_path / "notsb3.zip", "w") as z:
        z.writestr("readme.txt", "hello")
    cases["notsb3.zip"] = "neither a Stable-Baselines3 model"
    (tmp_path / "code.pkl").write_bytes(pickle.dumps(Payload()))  # a bare pickle: code only
    cases["code.pkl"] = "not a torch.save archive"
    buf = io.BytesIO()
    torch.save({"q_net.q_net.0.weight": Payload()}, buf)  # an SB3 zip whose policy.pth runs code
    _rewrite(path, tmp_path / "codepolicy.zip", policy_pth=buf.getvalue())
    cases["codepolicy.zip"] = "never runs their pickled code"
    torch.save(nn.Sequential(nn.Linear(4, 2)), tmp_path / "module.pt")  # a whole module, pickled
    cases["module.pt"] = "never runs their pickled code"
    _rewrite(path, tmp_path / "nojson.zip", data=b"{not json")
    cases["nojson.zip"] = "its 'data' member is not JSON"
    data = json.loads(zipfile.ZipFile(path).read("data"))
    data["action_space"] = {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": "AAAA", "_shape": [1]}
    _rewrite(path, tmp_path / "box.zip", data=json.dumps(data).encode())
    cases["box.zip"] = "kprc recycles policies of Discrete action spaces"
    data = json.loads(zipfile.ZipFile(path).read("data"))
    data["policy_kwargs"] = {":type:": "<class 'dict'>", ":serialized:": "AAAA", "dueling": True}
    _rewrite(path, tmp_path / "kwargs.zip", data=json.dumps(data).encode())
    cases["kwargs.zip"] = "policy_kwargs ['dueling'] may change the network"
    (tmp_path / "truncated.zip").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    cases["truncated.zip"] = "cannot be read"
    torch.save({"network.0.weight": torch.zeros(120, 4), "network.0.bias": torch.zeros(120)}, tmp_path / "bare.pt")
    cases["bare.pt"] = "is a bare state dict"
    for name, expected in cases.items():
        with pytest.raises(CheckpointError) as e:
            load_policy_file(tmp_path / name, space, n)
        assert name in str(e.value) and expected in str(e.value), str(e.value)
        assert "weights_only=False" not in str(e.value)  # never advise loading code
    assert not marker.exists()


def test_a_broadcast_tensor_is_refused_before_anything_touches_it(tmp_path):
    """A 2 KB file can hold a stride-0 view of 10^10 elements: checking its values, or copying it into a
    layer, would allocate 40 GB. Refused, for bare state dicts and our own checkpoints alike."""
    huge = torch.zeros(1).expand(10**5, 10**5)
    torch.save({"network.0.weight": huge, "network.0.bias": torch.zeros(3)}, tmp_path / "broadcast.pt")
    spec = {"arch": "mlp", "in_shape": [10**5], "hidden": [], "n_actions": 10**5}
    torch.save({"spec": spec, "state_dict": {"1.weight": huge, "1.bias": torch.zeros(3)}}, tmp_path / "ours.pt")
    assert (tmp_path / "broadcast.pt").stat().st_size < 10_000
    space = gymnasium.spaces.Box(0, 1, (10**5,), np.float32)
    for name, key, arch in (("broadcast.pt", "network.0.weight", "mlp"), ("ours.pt", "1.weight", None)):
        with pytest.raises(CheckpointError) as e:
            load_policy_file(tmp_path / name, space, 10**5, arch=arch)
        assert f"{name}: tensor '{key}' of shape [100000, 100000] is a view larger than its storage" in str(e.value)


# ---- CleanRL-style state dicts ------------------------------------------------------------------------


class _CleanDQNAtari(nn.Module):
    """CleanRL dqn_atari's Q-network layout: ``network`` (Nature CNN, Q-values), frames / 255 inside."""

    def __init__(self, n: int):
        super().__init__()
        self.network = nn.Sequential(nn.Conv2d(4, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                                     nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, 512), nn.ReLU(),
                                     nn.Linear(512, n))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.network(frames / 255.0)


class _CleanPPOAtari(nn.Module):
    """CleanRL ppo_atari's agent layout: a shared ``network`` trunk, ``actor`` logits, ``critic`` value."""

    def __init__(self, n: int):
        super().__init__()
        self.network = nn.Sequential(nn.Conv2d(4, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                                     nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(3136, 512), nn.ReLU())
        self.actor, self.critic = nn.Linear(512, n), nn.Linear(512, 1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.actor(self.network(frames / 255.0))


class _CleanDQN(nn.Module):
    """CleanRL dqn's Q-network layout (120, 84, ReLU), on the raw observation."""

    def __init__(self, d: int, n: int):
        super().__init__()
        self.network = nn.Sequential(nn.Linear(d, 120), nn.ReLU(), nn.Linear(120, 84), nn.ReLU(), nn.Linear(84, n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class _CleanPPO(nn.Module):
    """CleanRL ppo's agent layout: Tanh ``actor`` and ``critic`` MLPs, on the raw observation."""

    def __init__(self, d: int, n: int):
        super().__init__()
        self.actor = nn.Sequential(nn.Linear(d, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, n))
        self.critic = nn.Sequential(nn.Linear(d, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor(x)


ATARI = gymnasium.spaces.Box(0, 255, (4, 84, 84), np.uint8)
COUNTS = gymnasium.spaces.Box(0, 15, (6,), np.uint8)
"""A uint8 space whose bound is not 255: unit floats are raw / 15, and CleanRL's MLPs take the raw values."""

CLEANRL = {
    "dqn_atari": ("nature_cnn", lambda: _CleanDQNAtari(6), ATARI, 6),
    "ppo_atari": ("nature_cnn", lambda: _CleanPPOAtari(6), ATARI, 6),
    "dqn": ("mlp", lambda: _CleanDQN(6, 3), COUNTS, 3),
    "ppo": ("tanh_mlp", lambda: _CleanPPO(6, 3), COUNTS, 3),
}


@pytest.mark.parametrize("name", list(CLEANRL))
def test_cleanrl_state_dict_round_trip(tmp_path, name):
    arch, make, space, n = CLEANRL[name]
    torch.manual_seed(0)
    agent = make()
    path = tmp_path / f"{name}.cleanrl_model"
    torch.save(agent.state_dict(), path)
    loaded = load_policy_file(path, space, n, arch=arch)
    assert loaded.format == "state_dict" and "CleanRL" in loaded.meta["layout"]
    raw = np.random.default_rng(1).integers(0, int(space.high.max()) + 1, (64, *space.shape), dtype=np.uint8)
    with torch.no_grad():
        expected = agent(torch.from_numpy(raw).float())  # CleanRL feeds its networks the raw observation
        ours = loaded.net(to_unit_float(raw, space))
    torch.testing.assert_close(ours, expected, rtol=RTOL, atol=ATOL)
    assert torch.equal(ours.argmax(1), expected.argmax(1))


def test_kprc_bare_state_dict_and_kprc_checkpoint(tmp_path):
    spec = {"arch": "mlp", "in_shape": [13, 5, 5], "hidden": [16], "n_actions": 4}
    torch.manual_seed(0)
    net = build_network(spec)
    torch.save(net.state_dict(), tmp_path / "bare.pt")
    save_checkpoint(tmp_path / "ours.pt", net, spec, {"task": "T1"})
    space = _goalgrid().observation_space
    x = to_unit_float(_rollout(_goalgrid(), 50), space)
    bare = load_policy_file(tmp_path / "bare.pt", space, 4, arch="mlp")
    ours = load_policy_file(tmp_path / "ours.pt", space, 4)
    assert (bare.format, ours.format, ours.spec, ours.meta) == ("state_dict", "kpr", spec, {"task": "T1"})
    with torch.no_grad():
        assert torch.equal(bare.net(x), net(x)) and torch.equal(ours.net(x), net(x))
    with pytest.raises(CheckpointError, match="ours.pt holds a 'mlp' network, not 'nature_cnn'"):
        load_policy_file(tmp_path / "ours.pt", space, 4, arch="nature_cnn")


def test_state_dicts_that_do_not_fit_name_the_file_and_the_tensor(tmp_path):
    torch.save(_CleanDQNAtari(6).state_dict(), tmp_path / "atari.pt")
    with pytest.raises(CheckpointError, match=r"atari.pt is not a mlp state dict: its tensors \['network.0.bias'"):
        load_policy_file(tmp_path / "atari.pt", ATARI, 6, arch="mlp")
    with pytest.raises(CheckpointError, match=r"atari.pt gives 6 actions \(network.9.weight\); the env has 18"):
        load_policy_file(tmp_path / "atari.pt", ATARI, 18, arch="nature_cnn")
    with pytest.raises(CheckpointError, match=r"atari.pt: network.0.weight takes 4 channels; the env's observations have 3"):
        load_policy_file(tmp_path / "atari.pt", gymnasium.spaces.Box(0, 255, (3, 84, 84), np.uint8), 6, arch="nature_cnn")
    with pytest.raises(CheckpointError, match=r"atari.pt: network.7.weight takes 3136 inputs; the layer before gives 1024"):
        load_policy_file(tmp_path / "atari.pt", gymnasium.spaces.Box(0, 255, (4, 60, 60), np.uint8), 6,
                         arch="nature_cnn")
    with pytest.raises(CheckpointError, match=r"need images of at least 36x36 pixels; the env's observations are 4x32x32"):
        load_policy_file(tmp_path / "atari.pt", gymnasium.spaces.Box(0, 255, (4, 32, 32), np.uint8), 6,
                         arch="nature_cnn")
    state = _CleanDQN(6, 3).state_dict()
    state["network.0.weight"][0, 0] = float("nan")
    torch.save(state, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=r"nan.pt has non-finite weights in 'network.0.weight'"):
        load_policy_file(tmp_path / "nan.pt", COUNTS, 3, arch="mlp")
    extra = {**_CleanDQN(6, 3).state_dict(), "dueling.weight": torch.zeros(1, 84)}
    torch.save(extra, tmp_path / "extra.pt")
    with pytest.raises(CheckpointError, match=r"extra.pt holds tensors that CleanRL's dqn layout does not read: \['dueling.weight'\]"):
        load_policy_file(tmp_path / "extra.pt", COUNTS, 3, arch="mlp")


def test_every_architecture_name_has_a_reader():
    assert set(ARCH_LAYOUTS) == set(registry.NETWORK_ARCHS)


# ---- gradients flow through every loaded network -----------------------------------------------------


def _mynets(folder: Path) -> None:
    (folder / "mynets.py").write_text(
        "import torch\nfrom torch import nn\n\n"
        "def make(obs_shape, n_actions):\n"
        "    torch.manual_seed(0)\n"
        "    width = 1\n"
        "    for d in obs_shape:\n"
        "        width *= d\n"
        "    return nn.Sequential(nn.Flatten(), nn.Linear(width, 32), nn.ReLU(), nn.Linear(32, n_actions))\n\n"
        "def make_fixed():\n"
        "    torch.manual_seed(1)\n"
        "    return nn.Sequential(nn.Flatten(), nn.Linear(13 * 5 * 5, 4))\n\n"
        "def not_a_module():\n"
        "    return 3\n\n"
        "def wrong_shape():\n"
        "    return nn.Sequential(nn.Flatten(), nn.Linear(13 * 5 * 5, 7))\n\n"
        "class Detached(nn.Module):\n"
        "    def __init__(self):\n"
        "        super().__init__()\n"
        "        self.lin = nn.Linear(13 * 5 * 5, 4)\n"
        "    def forward(self, x):\n"
        "        return self.lin(x.flatten(1)).detach()\n\n"
        "def detached():\n"
        "    return Detached()\n\n"
        "def two_required(a, b, c):\n"
        "    return None\n\n"
        "def boom():\n"
        "    raise RuntimeError('no GPU here')\n")




def _tiny_recycling(folder: Path, main: str, t2: str = "", t6: str = "", t3: str = "") -> ir.Program:
    """tests/data/tiny.kpr with the given policy sources (a task left "" is trained as in the file)."""
    text = TINY.read_text()
    for task, policy in (("TM", main), ("T2", t2), ("T6", t6), ("T3", t3)):
        if policy:
            start = text.index(f"{'main' if task == 'TM' else 'task'} {task} ")
            end = text.index("}", start)
            text = text[:end] + f"  policy = {policy}\n" + text[end:]
    text = text.replace("methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]", "methods = [main, kpr]")
    return program_of(text, folder / "recycled.kpr")


def _probe(n: int = 8) -> np.ndarray:
    env = _goalgrid()
    return to_unit_float(_rollout(env, n, seed=3), env.observation_space).numpy()


@pytest.fixture(scope="module")
def gradient_nets(sb3, tmp_path_factory) -> dict[str, tuple[nn.Module, torch.Tensor]]:
    """Every kind of loaded network with a batch of its unit-float observations."""
    out = {}
    for name, (path, _, env) in sb3.items():
        obs = _rollout(env, 16, seed=5)
        out[f"sb3 {name}"] = (load_policy_file(path, env.observation_space, int(env.action_space.n)).net,
                              to_unit_float(obs, env.observation_space))
    folder = tmp_path_factory.mktemp("cleanrl")
    for name, (arch, make, space, n) in CLEANRL.items():
        torch.manual_seed(0)
        torch.save(make().state_dict(), folder / f"{name}.pt")
        raw = np.random.default_rng(2).integers(0, int(space.high.max()) + 1, (16, *space.shape), dtype=np.uint8)
        out[f"cleanrl {name}"] = (load_policy_file(folder / f"{name}.pt", space, n, arch=arch).net,
                                  to_unit_float(raw, space))
    _mynets(folder)
    program = _tiny_recycling(folder, 'module("mynets:make")')
    out["module"] = (bind(program, program.main, _probe()).net, torch.from_numpy(_probe(16)))
    return out


@pytest.mark.parametrize("name", [f"sb3 {n}" for n in SB3_CASES] + [f"cleanrl {n}" for n in CLEANRL] + ["module"])
def test_gradients_flow_through_every_loaded_network(gradient_nets, name):
    net, x = gradient_nets[name]
    x = x.clone().requires_grad_(True)
    logits = net(x)
    labels = logits.argmax(1)
    (grad,) = torch.autograd.grad(torch.nn.functional.cross_entropy(logits, labels, reduction="sum"), x)
    assert grad.shape == x.shape and bool(grad.abs().sum() > 0)
    adversarial = FGSM(eps=0.05)(net, x.detach())  # (it clips to [0, 1]: CartPole's floats are not unit ones)
    assert bool((adversarial != x.detach()).any())
    assert all(not p.requires_grad for p in net.parameters())  # frozen: attacks move the input only


# ---- binding through a .kpr ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def goalgrid_zips(sb3) -> dict[str, Path]:
    return {"dqn": sb3["dqn_mlp_goalgrid_tanh"][0], "ppo": sb3["ppo_mlp_goalgrid"][0]}


def test_a_kpr_whose_tasks_recycle_sb3_cleanrl_and_module_policies_binds(goalgrid_zips, tmp_path, sb3):
    """End to end: `kprc check` accepts the file, and the study's binding step (`train_policies`, which
    trains nothing here) resolves every policy; the recycled SB3 policy decides as SB3 does on the
    study's own probe observations, and an FGSM step through it changes the input."""
    import shutil

    from runtime.study.plan import make_plan
    from runtime.study.policies import train_policies

    for name, path in goalgrid_zips.items():
        shutil.copy(path, tmp_path / f"{name}.zip")
    torch.manual_seed(0)
    agent = nn.Module()  # CleanRL's dqn layout, a Flatten first for the gridworld's planes
    agent.network = nn.Sequential(nn.Flatten(), nn.Linear(13 * 5 * 5, 120), nn.ReLU(), nn.Linear(120, 84), nn.ReLU(),
                                  nn.Linear(84, 4))
    torch.save(agent.state_dict(), tmp_path / "agent.cleanrl_model")
    _mynets(tmp_path)
    program = _tiny_recycling(tmp_path, 'checkpoint("dqn.zip")', t2='checkpoint("ppo.zip")',
                       t6='checkpoint("agent.cleanrl_model", arch = mlp)', t3='module("mynets:make")')
    assert program.main.policy == ir.CheckpointSource(path=(tmp_path / "dqn.zip").resolve())
    assert program.tasks["T6"].policy.arch == "mlp" and program.tasks["T3"].policy.kind == "module"
    plan = make_plan(program, out=tmp_path / "run", budget="smoke")
    policies = train_policies(plan)
    sources = {policies.main.source, *(p.source for p in policies.aux.values())}
    assert sources == {"checkpoint", "module"} and policies.aux["T3"].differentiable
    assert policies.main.meta["format"] == "stable-baselines3" and policies.aux["T6"].meta["layout"] == "CleanRL's dqn layout"
    probe = plan.probe()
    model = sb3["dqn_mlp_goalgrid_tanh"][1]
    raw = np.rint(probe).astype(np.uint8)  # goalgrid's planes are {0, 1}: the unit floats are the raw values
    with torch.no_grad():
        ours = policies.main.net(torch.from_numpy(probe))
    assert np.array_equal(ours.argmax(1).numpy(), model.predict(raw, deterministic=True)[0])
    x = torch.from_numpy(probe)
    assert bool((FGSM(eps=0.1)(policies.main.net, x) != x).any())
    assert not (tmp_path / "run" / "policies").exists()  # nothing was trained


def test_module_factories_and_their_errors_name_the_task(tmp_path):
    _mynets(tmp_path)
    probe = _probe()
    program = _tiny_recycling(tmp_path, 'module("mynets:make_fixed")')
    bound = bind(program, program.main, probe)
    assert bound.source == "module" and bound.differentiable and bound.spec is None
    again = bind(program, program.main, probe)
    assert again.key == bound.key  # a seeded factory: the same weights, the same cache key
    expected = {
        "not_a_module": "returned a int, not a torch nn.Module",
        "wrong_shape": "returned (8, 7) for observations [8, 13, 5, 5]; expected (8, 4) logits",
        "detached": "is not differentiable in its observation",
        "two_required": "takes neither no argument nor (obs_shape, n_actions)",
        "boom": "failed: RuntimeError('no GPU here')",
        "missing": "module 'mynets' has no function 'missing'",
    }
    for function, message in expected.items():
        program = _tiny_recycling(tmp_path, f'module("mynets:{function}")')
        with pytest.raises(BindError) as e:
            bind(program, program.main, probe)
        assert "recycled.kpr:4:1: task TM" in str(e.value) and message in str(e.value), str(e.value)
    program = _tiny_recycling(tmp_path, 'module("nomodule:make")')
    with pytest.raises(BindError, match="cannot import module factory module 'nomodule'"):
        bind(program, program.main, probe)


def test_a_checkpoint_that_does_not_fit_is_a_bind_error_naming_task_and_file(sb3, tmp_path):
    import shutil

    shutil.copy(sb3["dqn_mlp_cartpole"][0], tmp_path / "cartpole.zip")
    program = _tiny_recycling(tmp_path, 'checkpoint("cartpole.zip")')
    with pytest.raises(BindError) as e:
        bind(program, program.main, _probe())
    msg = str(e.value)
    assert "recycled.kpr:4:1: task TM" in msg and "cartpole.zip takes 2 actions; the env has 4 (env goalgrid)" in msg, msg


# ---- the language side ------------------------------------------------------------------------------


def test_check_parses_the_new_sources_into_typed_ir(tmp_path):
    (tmp_path / "agent.cleanrl_model").write_bytes(b"")  # `kprc check` never opens it
    (tmp_path / "dqn.zip").write_bytes(b"")
    program = _tiny_recycling(tmp_path, 'module("pkg.nets:make")', t2='checkpoint("agent.cleanrl_model", arch = "nature_cnn")',
                       t6='checkpoint("dqn.zip")')
    assert program.main.policy == ir.ModuleSource(module="pkg.nets", function="make")
    assert program.tasks["T2"].policy == ir.CheckpointSource(path=(tmp_path / "agent.cleanrl_model").resolve(),
                                                             arch="nature_cnn")
    assert program.tasks["T6"].policy.arch is None
    # a module is differentiable: gradient attacks on a module main policy are fine (a rule's are E113)
    assert program.experiment.attacks == ("fgsm",)


def test_check_never_imports_a_module_factory(tmp_path):
    (tmp_path / "probe_nets.py").write_text(f"open({str(tmp_path / 'IMPORTED')!r}, 'w').close()\ndef make(): pass\n")
    text = TINY.read_text().replace('main TM "find the orange star T and avoid the blue diamond O" {',
                                    'main TM "find the orange star T and avoid the blue diamond O" {\n'
                                    '    policy = module("probe_nets:make")')
    (tmp_path / "f.kpr").write_text(text)
    code = ("import sys; from kprlang.cli import main; rc = main(['check', sys.argv[1]]);"
            "assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "f.kpr")], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (tmp_path / "IMPORTED").exists()


def test_the_runtime_reads_sb3_zips_without_importing_sb3(sb3):
    """SB3 is a test dependency only: binding a zip imports neither it nor cloudpickle."""
    path, _, env = sb3["dqn_mlp_cartpole"]
    code = ("import sys, gymnasium, numpy as np; from runtime.policy.foreign import load_policy_file;"
            "space = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32);"
            "load_policy_file(sys.argv[1], space, 2);"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('stable_baselines3', 'cloudpickle')];"
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
