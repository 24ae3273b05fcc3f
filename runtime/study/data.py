"""Stages 2 and 3: the fusion data (eq. 7) and the state encoder fitted on it.

Fusion data: the states of ``fusion_episodes`` main-policy episodes in the benign env, labelled with the
main policy's greedy argmax on the clean observation (eq. 7's label), and the auxiliary policies'
distributions on them. How the episodes are driven is the experiment's ``fusion_data``
(`kprlang.registry.FUSION_DATA`):

* ``greedy``: the main policy's argmax (eq. 7 read literally);
* ``epsilon``: a uniformly random action with probability `EPSILON`, else the argmax;
* ``noise``: the argmax on the observation plus uniform noise of L-inf radius ``eps`` (the study's attack
  radius), clipped to [0, 1].

Every fifth episode (`held_out_episodes`) is held out: the fusion models and the distilled student are
fitted on the other episodes' states, and their agreement with the main policy on the held-out ones
is what the run reports (a state seen in training is not a test of it; one episode's states are close
to one another, so the split is by episode). The state VAE reads every state: it fits observations
alone, never the labels.

The noise only steers the episodes: the state stored (and labelled, and fed to the VAE and the auxiliary
policies) is the clean observation the env produced. The mode decides which states the fusion models
see, not how their inputs are perturbed; training on perturbed inputs is the ``kpr_at`` method's
`attacked_states`, which keeps that a separate, separately labelled row.

The state encoder: a VAE trained on reconstruction alone and then frozen (DESIGN.md section 3); its
posterior mean is the state node's feature ``z_s``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from runtime.attacks import make_attack
from runtime.policy.bind import RulePolicy
from runtime.envs import storage_high, to_unit_float, unit_float
from runtime.fusion.vae import CHUNK, MLPVAE, VAE, ConvVAE, VAEConfig, fit_vae
from runtime.exec.logs import Progress
from runtime.fusion.methods import aux_distributions
from runtime.policy.checkpoint import checkpoint_bytes, freeze, load_into
from runtime.exec.store import Artifact
from runtime.study.plan import StudyPlan
from runtime.study.policies import Policies

log = logging.getLogger("kprc.study")

EMBEDDING = "input centred on the mean image, He init; latent centred, active units scaled to unit variance"
"""How `VAE.embed` normalises the latent (set by `fit_vae`): part of the VAE's spec, so a change of rule
refits the VAE and what reads it."""


EPSILON = 0.1
"""The random-action probability of ``fusion_data = epsilon`` (as `kprlang.registry.FUSION_DATA` says)."""

_HOW = {"greedy": "greedy", "epsilon": f"epsilon-greedy, epsilon {EPSILON}",
        "noise": "greedy on uniformly noised observations"}

AT_ATTACK = "pgd"
"""The attack (against the main policy, at the study's eps) whose outputs train ``kpr_at``; a rule-based
main policy has no gradient, and is attacked by ``square`` instead."""


HELD_OUT_EVERY = 5
"""Every fifth fusion-data episode is held out (`held_out_episodes`)."""


def held_out_episodes(n_episodes: int) -> list[int]:
    """The held-out episodes' indices among ``n_episodes``: every `HELD_OUT_EVERY`-th (4, 9, ...); the
    last one when there are fewer (a smoke run's 2); none for a single episode."""
    if n_episodes < 2:
        return []
    return list(range(HELD_OUT_EVERY - 1, n_episodes, HELD_OUT_EVERY)) or [n_episodes - 1]


def held_out_mask(episode: Tensor, n_episodes: int) -> Tensor:
    """``(N,)`` bool: which of the states whose episodes ``episode`` ``(N,)`` gives are held out."""
    held = torch.tensor(held_out_episodes(n_episodes), dtype=torch.long, device=episode.device)
    return torch.isin(episode, held)


SPLIT = {"held_out": f"every {HELD_OUT_EVERY}th episode"}
"""How the fusion data are split (part of the key of every model fitted on the training part)."""


@dataclass(frozen=True)
class FusionData:
    obs: Tensor
    """``(N, *obs_shape)`` as the env stores them (uint8 frames or planes: 4x smaller than float, 113 KB
    against 28 KB an Atari state), on the study's device; `unit` gives the networks' float input."""
    high: float | None
    """What `unit` divides stored integer observations by (`runtime.envs.storage_high`)."""
    targets: Tensor
    """``(N,)`` the main policy's argmax (eq. 7's label)."""
    aux_probs: Tensor
    """``(N, n_aux, |A|)`` in the plan's ``aux_names`` order."""
    episode: Tensor
    """``(N,)`` long: the episode each state comes from (0 .. ``fusion_episodes - 1``)."""
    key: list
    """What the data are a function of (part of every fusion model's key)."""
    info: dict
    """How they were collected (the run log and the results' ``training["fusion_data"]``)."""

    def unit(self, x: Tensor | None = None) -> Tensor:
        """Stored observations (default: all of them) as float32 in [0, 1], exactly as the evaluation
        feeds them (`runtime.envs.unit_float`)."""
        return unit_float(self.obs if x is None else x, self.high)

    @property
    def held_out(self) -> Tensor:
        """``(N,)`` bool: the states of the held-out episodes (`held_out_episodes`)."""
        return held_out_mask(self.episode, int(self.info["episodes"]))

    def chunks(self, mask: Tensor | None = None) -> Iterator[Tensor]:
        """`unit` of consecutive slices of `CHUNK` states (whole-set passes that fit in memory); of the
        states ``mask`` ``(N,)`` bool selects, when given."""
        return _chunks(self.obs if mask is None else self.obs[mask], self.high)


def _chunks(stored: Tensor, high: float | None) -> Iterator[Tensor]:
    for start in range(0, len(stored), CHUNK):
        yield unit_float(stored[start:start + CHUNK], high)


@dataclass(frozen=True)
class StateEncoder:
    vae: VAE
    """Frozen."""
    z: Tensor
    """``(N, latent_dim)``: the posterior means of the fusion data's states."""
    key: str
    info: dict


def collect(plan: StudyPlan, policies: Policies) -> FusionData:
    """The fusion data of the experiment's ``fusion_data`` mode (see the module docstring)."""
    mode, eps = plan.exp.fusion_data, plan.exp.eps
    if mode not in _HOW:  # one entry per `kprlang.registry.FUSION_DATA` mode (a test holds them in step)
        raise ValueError(f"unknown fusion_data {mode!r}")
    main = policies.main.net
    env = plan.adapter.make(plan.program.main.reward, plan.budget.fusion_episodes,
                            plan.seed_of("fusion-data"), autoreset=False)
    generator = torch.Generator().manual_seed(plan.seed_of("fusion-data", mode))
    high = storage_high(env.single_observation_space)
    obs, _ = env.reset()
    states, episodes = [], []
    with torch.no_grad():
        while not env.done.all():
            x = to_unit_float(obs, env.single_observation_space)
            states.append(torch.from_numpy(obs[~env.done]))  # stored as the env stores them
            episodes.append(torch.from_numpy(np.flatnonzero(~env.done)))
            if mode == "noise":
                noise = torch.rand(x.shape, generator=generator, dtype=x.dtype)
                actions = main((x + (2 * noise - 1) * eps).clamp(0.0, 1.0)).argmax(dim=1)
            else:
                actions = main(x).argmax(dim=1)
            if mode == "epsilon":
                explore = torch.rand(len(x), generator=generator) < EPSILON
                random = torch.randint(plan.adapter.n_actions, (len(x),), generator=generator)
                actions = torch.where(explore, random, actions)
            obs, *_ = env.step(actions.numpy())
        stored = torch.cat(states).to(plan.device)
        episode = torch.cat(episodes).long().to(plan.device)
    with torch.no_grad():
        main = main.to(plan.device)
        aux = [policies.aux[n].net.to(plan.device) for n in plan.aux_names]
        targets = torch.cat([main(c).argmax(dim=1) for c in _chunks(stored, high)])  # eq. 7's label: clean greedy
        aux_probs = torch.cat([aux_distributions(aux, c) for c in _chunks(stored, high)])
    held_out = held_out_episodes(plan.budget.fusion_episodes)
    held = held_out_mask(episode, plan.budget.fusion_episodes)
    counts = torch.bincount(targets.cpu(), minlength=plan.adapter.n_actions)
    top, meanings = int(counts.argmax()), plan.program.env.action_meanings
    name = lambda action: meanings[action] if action < len(meanings) else str(action)  # noqa: E731
    info = {"mode": mode, "episodes": plan.budget.fusion_episodes, "states": len(stored),
            "distinct_states": len(torch.unique(stored.flatten(1), dim=0)), "held_out_episodes": len(held_out),
            "held_out_states": int(held.sum()), "main_top_action": name(top),
            "main_top_action_share": round(float(counts[top]) / max(len(targets), 1), 4)}
    if (prior := majority_agreement(targets, held, plan.adapter.n_actions)) is not None:
        info |= {"prior_action": name(prior[0]), "prior_agreement": round(prior[1], 4)}
    how = _HOW[mode] + (f" of radius {eps:g}" if mode == "noise" else "")
    log.info("fusion data (%s): %d states (%d distinct) of %d main-policy episodes; %d episodes (%d states) "
             "held out; the main policy's greedy action on them is most often %s (%.1f%%)", how, len(stored),
             info["distinct_states"], plan.budget.fusion_episodes, info["held_out_episodes"], info["held_out_states"],
             info["main_top_action"], 100 * info["main_top_action_share"])
    return FusionData(obs=stored, high=high, targets=targets, aux_probs=aux_probs, episode=episode,
                      key=fusion_data_key(plan, policies), info=info)


def majority_agreement(targets: Tensor, held: Tensor, n_actions: int) -> tuple[int, float] | None:
    """The prior a fitted fusion model must beat: the training states' most frequent label among
    ``targets`` ``(N,)`` (``held`` ``(N,)`` bool marks the held-out states) and the fraction of the
    held-out states it is the label of, the held-out agreement of a model that always takes it. None
    where either part is empty."""
    if not held.any() or held.all():
        return None
    action = int(torch.bincount(targets[~held].cpu(), minlength=n_actions).argmax())
    return action, float((targets[held] == action).float().mean())


def fusion_data_key(plan: StudyPlan, policies: Policies) -> list:
    """What the fusion data `collect` gathers are a function of: part of the VAE's and every fusion
    model's key, known without collecting them."""
    mode, eps = plan.exp.fusion_data, plan.exp.eps
    key = [policies.main.key, plan.budget.fusion_episodes, plan.seed, plan.adapter.cache_key(), plan.device]
    if mode != "greedy":  # greedy data keep the key they had before the modes existed
        key.append({"fusion_data": mode, **({"epsilon": EPSILON} if mode == "epsilon" else {"eps": eps})})
    return key


@dataclass(frozen=True)
class EncoderJob:
    """The state VAE before it is fitted or loaded: the network (freshly initialised), its spec (the
    checkpoint's), its training config and its artifact."""

    vae: VAE
    spec: dict
    config: VAEConfig
    artifact: Artifact


def state_encoder_model(plan: StudyPlan, data_key: list, in_shape: Sequence[int], device: str) -> EncoderJob:
    """The replicate's state VAE on ``device``, keyed by the fusion data's key (`fusion_data_key`) as
    `fit_state_encoder` keys it; ``in_shape``: one stored observation's shape."""
    b = plan.budget
    in_shape = list(in_shape)
    if plan.adapter.state_encoder == "conv":  # appendix E's image VAE
        spec = {"arch": "conv_vae", "in_shape": in_shape, "latent_dim": b.latent_dim, "seed": plan.seed_of("vae"),
                "embedding": EMBEDDING}
        vae: VAE = ConvVAE(in_shape, b.latent_dim, seed=spec["seed"])
    else:
        spec = {"arch": "mlp_vae", "in_shape": in_shape, "latent_dim": b.latent_dim,
                "hidden": b.vae_hidden, "seed": plan.seed_of("vae"), "embedding": EMBEDDING}
        vae = MLPVAE(in_shape, b.latent_dim, hidden=spec["hidden"], seed=spec["seed"])
    config = dataclasses.replace(b.vae, seed=plan.seed_of("vae-fit"))
    return EncoderJob(vae=vae.to(device), spec=spec, config=config,
                      artifact=plan.store.artifact("fusion", "vae", [data_key, spec, config]))


def fit_state_encoder(plan: StudyPlan, data: FusionData) -> StateEncoder:
    b = plan.budget
    job = state_encoder_model(plan, data.key, data.obs.shape[1:], plan.device)
    vae, spec, config, artifact = job.vae, job.spec, job.config, job.artifact

    def build() -> dict:
        with Progress(b.vae.max_epochs, "fitting state VAE (early stopping)") as progress:
            return fit_vae(vae, data.obs, config, unit=data.unit,
                           progress=lambda epoch, loss: progress.update(f"held-out loss {loss:.2f}"))

    info = plan.store.get_or_create(artifact, build, lambda meta: checkpoint_bytes(vae, spec, meta),
                                    lambda path: load_into(path, vae, spec))
    log.info("state VAE: %d epochs; held-out reconstruction %.2f nats against %.2f for the mean image, KL %.2f, "
             "%d of %d units active", info["epochs"], info["recon"], info["mean_image"], info["kl"],
             info["active_units"], b.latent_dim)
    if info["collapsed"]:
        log.warning("the state VAE has collapsed (held-out reconstruction %.2f nats, mean image %.2f, %d active "
                    "units, %d epochs): the state node carries almost nothing; a KL warm-up (the budget's VAEConfig "
                    "kl_warmup_epochs, %d) or a smaller KL weight (beta, %g) lets the latent keep what the "
                    "observations hold beyond their mean", info["recon"], info["mean_image"], info["active_units"],
                    info["epochs"], config.kl_warmup_epochs, config.beta)
    freeze(vae)
    with torch.no_grad():
        z = torch.cat([vae.embed(c) for c in data.chunks()])
    return StateEncoder(vae=vae, z=z, key=artifact.path.name, info=info)


def attack_spec(plan: StudyPlan, policies: Policies) -> dict:
    """What `attacked_states` are a function of besides the fusion data and the state encoder (part of
    the ``kpr_at`` models' keys)."""
    attack = "square" if isinstance(policies.main.net, RulePolicy) else AT_ATTACK
    return {"attack": attack, "settings": plan.budget.attacks.of(attack), "eps": plan.exp.eps,
            "victim": policies.main.key, "seed": plan.seed_of("kpr_at", attack, plan.exp.eps)}


def attacked_states(plan: StudyPlan, policies: Policies, data: FusionData, encoder: StateEncoder
                    ) -> tuple[Tensor, Tensor]:
    """``kpr_at``'s extra training states: every fusion-data state attacked by `AT_ATTACK` against the main
    policy (target main) at the study's eps, deterministically (seeded by `attack_spec`). Returns the
    auxiliary distributions ``(N, n_aux, |A|)`` and the VAE latents ``(N, latent_dim)`` of the attacked
    observations; their labels are the clean states' (``data.targets``)."""
    spec = attack_spec(plan, policies)
    main = policies.main.net.to(plan.device)
    attack = make_attack(spec["attack"], spec["eps"], torch.Generator(device=plan.device).manual_seed(spec["seed"]),
                         plan.budget.attacks)
    adv = attack(main, data.unit())
    with torch.no_grad():
        aux_probs = aux_distributions([policies.aux[n].net.to(plan.device) for n in plan.aux_names], adv)
        z = encoder.vae.embed(adv)
        flipped = float((main(adv).argmax(dim=1) != data.targets).float().mean())
    log.info("kpr_at: %d fusion-data states attacked by %s at eps %g against the main policy (%.0f%% of its "
             "actions changed)", len(adv), spec["attack"], spec["eps"], 100 * flipped)
    return aux_probs, z


__all__ = ["AT_ATTACK", "EPSILON", "HELD_OUT_EVERY", "SPLIT", "held_out_episodes", "EncoderJob", "FusionData", "StateEncoder", "attack_spec", "attacked_states",
           "collect", "fit_state_encoder", "fusion_data_key", "state_encoder_model"]
