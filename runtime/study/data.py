"""Stages 2 and 3: the fusion data (eq. 7) and the state encoder fitted on it.

Fusion data: the states of ``fusion_episodes`` greedy main-policy episodes in the benign env, labelled
with the main policy's argmax, and the auxiliary policies' distributions on them. The state encoder:
a VAE trained on reconstruction alone and then frozen (DESIGN.md section 3); its posterior mean is
the state node's feature ``z_s``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from runtime.envs import to_unit_float
from runtime.fusion.vae import MLPVAE, VAE, fit_vae
from runtime.logs import Progress
from runtime.methods import aux_distributions
from runtime.policies import freeze, load_into, save_checkpoint
from runtime.study.plan import StudyPlan
from runtime.study.policies import Policies

log = logging.getLogger("kprc.study")

EMBEDDING = "centred; active units scaled to unit variance"
"""How `VAE.embed` normalises the latent (set by `fit_vae`): part of the VAE's spec, so a change of rule
refits the VAE and what reads it."""


@dataclass(frozen=True)
class FusionData:
    obs: Tensor
    """``(N, *obs_shape)`` float in [0, 1], on the study's device."""
    targets: Tensor
    """``(N,)`` the main policy's argmax (eq. 7's label)."""
    aux_probs: Tensor
    """``(N, n_aux, |A|)`` in the plan's ``aux_names`` order."""
    key: list
    """What the data are a function of (part of every fusion model's key)."""


@dataclass(frozen=True)
class StateEncoder:
    vae: VAE
    """Frozen."""
    z: Tensor
    """``(N, latent_dim)``: the posterior means of the fusion data's states."""
    key: str
    info: dict


def collect(plan: StudyPlan, policies: Policies) -> FusionData:
    main = policies.main.net
    env = plan.adapter.make(plan.program.main.reward, plan.budget.fusion_episodes,
                            plan.seed_of("fusion-data"), autoreset=False)
    obs, _ = env.reset()
    states = []
    with torch.no_grad():
        while not env.done.all():
            x = to_unit_float(obs, env.single_observation_space)
            states.append(x[torch.from_numpy(~env.done)])
            obs, *_ = env.step(main(x).argmax(dim=1).numpy())
        x = torch.cat(states)
        targets = main(x).argmax(dim=1)
    x, targets = x.to(plan.device), targets.to(plan.device)
    with torch.no_grad():
        aux_probs = aux_distributions([policies.aux[n].net.to(plan.device) for n in plan.aux_names], x)
    log.info("fusion data: %d states of %d main-policy episodes", len(x), plan.budget.fusion_episodes)
    return FusionData(obs=x, targets=targets, aux_probs=aux_probs,
                      key=[policies.main.key, plan.budget.fusion_episodes, plan.seed, plan.adapter.cache_key(),
                           plan.device])


def fit_state_encoder(plan: StudyPlan, data: FusionData) -> StateEncoder:
    b = plan.budget
    spec = {"arch": "mlp_vae", "in_shape": list(data.obs.shape[1:]), "latent_dim": b.latent_dim,
            "hidden": b.vae_hidden, "seed": plan.seed_of("vae"), "embedding": EMBEDDING}
    config = dataclasses.replace(b.vae, seed=plan.seed_of("vae-fit"))
    artifact = plan.store.artifact("fusion", "vae", [data.key, spec, config])
    vae = MLPVAE(spec["in_shape"], spec["latent_dim"], hidden=spec["hidden"], seed=spec["seed"]).to(plan.device)

    def build() -> dict:
        with Progress(b.vae.max_epochs, "fitting state VAE (early stopping)", plan.progress) as progress:
            return fit_vae(vae, data.obs, config, progress=lambda epoch, loss: progress.update(f"held-out loss {loss:.2f}"))

    info = plan.store.get_or_create(artifact, build, lambda path, meta: save_checkpoint(path, vae, spec, meta),
                                    lambda path: load_into(path, vae, spec))
    log.info("state VAE: %d epochs; held-out reconstruction %.2f nats against %.2f for the mean image, KL %.2f, "
             "%d of %d units active", info["epochs"], info["recon"], info["mean_image"], info["kl"],
             info["active_units"], b.latent_dim)
    if info["collapsed"]:
        log.warning("the state VAE has collapsed (held-out reconstruction %.2f nats, mean image %.2f, %d active "
                    "units): the state node carries almost nothing; raise the budget's VAE epochs",
                    info["recon"], info["mean_image"], info["active_units"])
    freeze(vae)
    with torch.no_grad():
        z = vae.embed(data.obs)
    return StateEncoder(vae=vae, z=z, key=artifact.path.name, info=info)


__all__ = ["FusionData", "StateEncoder", "collect", "fit_state_encoder"]
