"""State VAEs (Kingma & Welling, 2014) whose posterior mean is the state feature ``z_s`` of the fusion
(paper section 3.1, appendix E). Trained on reconstruction alone and frozen while the fusion trains
(DESIGN.md section 3)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F


LEAKY_SLOPE = 0.01
"""The negative slope of the image VAE's leaky ReLUs (PyTorch's default), and of the He initialisation
of every VAE (for the MLP's plain ReLUs its gain differs from ReLU's by 5e-5)."""

MEAN_CLAMP = 1e-3
"""The mean image is clamped to ``[MEAN_CLAMP, 1 - MEAN_CLAMP]`` before its logit (`VAE.mean_image`): an
entry constant over the training states would otherwise get an infinite logit.

Why the centring: on food court frames (64 px, 3,000 states) the mean image's cross-entropy is 6,300
nats a state and the frames' own entropy 6,197, so what a latent can explain is 103 nats, in a few
hundred pixels. Measured (256 frames, batch 32, 100 Adam steps, a plain autoencoder): default init and
no centring stayed at the mean image (6,293 nats); He init alone reached 6,241, centring alone 6,271,
both 6,220."""


class VAE(nn.Module):
    """A Gaussian-latent VAE with a Bernoulli decoder, for observations in ``[0, 1]``.

    Subclasses build ``encoder`` (observations ``(B, *in_shape)`` -> ``(B, 2 * latent_dim)``, the
    posterior mean and log-variance side by side) and ``decoder`` (``(B, latent_dim)`` -> Bernoulli
    logits ``(B, *in_shape)``). Both are centred on ``mean_image`` ``(*in_shape)``, the training states'
    per-entry mean (`fit_vae` sets it; 0.5 before): the encoder reads ``x - mean_image`` and the
    decoder's logits are added to ``logit(mean_image)`` (clamped to `MEAN_CLAMP`), so the networks learn
    only how a state departs from the mean image, whose own reconstruction costs them nothing.
    """

    encoder: nn.Module
    decoder: nn.Module

    def __init__(self, in_shape: Sequence[int], latent_dim: int) -> None:
        super().__init__()
        self.in_shape = tuple(int(d) for d in in_shape)
        self.latent_dim = latent_dim
        # The state node reads the latent standardised over the training states (`fit_vae` sets them).
        self.register_buffer("z_loc", torch.zeros(latent_dim))
        self.register_buffer("z_scale", torch.ones(latent_dim))
        self.register_buffer("mean_image", torch.full(self.in_shape, 0.5))

    def reset_parameters(self) -> None:
        """He initialisation (He et al. 2015, for the leaky ReLUs) of every weight, zero biases. PyTorch's
        default layer init shrinks the signal layer by layer: through appendix E's five convolutions the
        posterior means of food court frames had a variance of 1e-7 across states at init, the encoder's
        gradient norm was 1e-5 to 1e-3 of the decoder's over the first 25 steps, and the VAE collapsed
        before its latent carried anything."""
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(module.weight, a=LEAKY_SLOPE, nonlinearity="leaky_relu")
                nn.init.zeros_(module.bias)

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, *in_shape)`` -> posterior ``(mu, logvar)``, each ``(B, latent_dim)``."""
        mu, logvar = self.encoder(x - self.mean_image).chunk(2, dim=-1)
        return mu, logvar

    def embed(self, x: Tensor) -> Tensor:
        """The state feature ``z_s``: the posterior mean ``(B, latent_dim)``, centred on the training
        states' mean and, for active units, divided by their standard deviation (``z_loc``, ``z_scale``);
        deterministic and differentiable in ``x``."""
        return (self.encode(x)[0] - self.z_loc) / self.z_scale

    def forward(self, x: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """``(recon_logits (B, *in_shape), mu, logvar)``. In training mode the decoder reads a
        reparameterised sample ``mu + exp(logvar / 2) * eps``, ``eps ~ N(0, I)`` drawn from
        ``generator`` (the global RNG when None); in eval mode it reads ``mu``. ``sigmoid(recon_logits)``
        is the reconstruction in ``[0, 1]``."""
        mu, logvar = self.encode(x)
        z = mu
        if self.training:
            device = generator.device if generator is not None else mu.device
            eps = torch.randn(mu.shape, generator=generator, device=device, dtype=mu.dtype).to(mu.device)
            z = mu + torch.exp(0.5 * logvar) * eps
        offset = torch.logit(self.mean_image.clamp(MEAN_CLAMP, 1 - MEAN_CLAMP))
        return self.decoder(z) + offset, mu, logvar

    def loss(self, x: Tensor, beta: float = 1.0, generator: torch.Generator | None = None) -> Tensor:
        """The negative ELBO per state, averaged over the batch: the Bernoulli reconstruction
        cross-entropy summed over the observation's entries, plus ``beta`` times
        :math:`KL(\\mathcal{N}(\\mu, \\sigma^2) \\Vert \\mathcal{N}(0, I))` summed over the latent."""
        recon_logits, mu, logvar = self(x, generator)
        recon = F.binary_cross_entropy_with_logits(recon_logits, x, reduction="none").flatten(1).sum(dim=1)
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=1)
        return (recon + beta * kl).mean()


class MLPVAE(VAE):
    """A VAE with one hidden layer each way, for small observations (the gridworld's one-hot planes):
    ``flatten -> Linear(D, hidden) -> ReLU -> Linear(hidden, 2 latent)`` and
    ``Linear(latent, hidden) -> ReLU -> Linear(hidden, D) -> unflatten``, ``D = prod(in_shape)``.

    Shapes: x ``(B, *in_shape)`` in ``[0, 1]``; latents ``(B, latent_dim)``.
    """

    def __init__(self, in_shape: Sequence[int], latent_dim: int = 16, hidden: int = 256, seed: int = 0) -> None:
        super().__init__(in_shape, latent_dim)
        width = math.prod(self.in_shape)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = nn.Sequential(nn.Flatten(), nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, 2 * latent_dim))
            self.decoder = nn.Sequential(
                nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, width), nn.Unflatten(1, self.in_shape)
            )
            self.reset_parameters()


class ConvVAE(VAE):
    """The image VAE of appendix E.

    Encoder: five ``Conv2d(kernel 3, stride 2, padding 1) -> LeakyReLU`` with widths
    ``{32, 64, 128, 256, 512}``, then one linear layer to ``2 * latent_dim``. Decoder: a linear layer
    back to the last feature map, the four transposed convolutions that mirror the encoder's widths
    (512 -> 256 -> 128 -> 64 -> 32), the additional transposed convolution (32 -> 32) that restores the
    input resolution, and a 3x3 convolution to the input channels (Bernoulli logits); the layout of the
    PyTorch-VAE reference the paper's description matches. Each transposed convolution's output
    padding is chosen so the decoder retraces the encoder's feature-map sizes exactly (84 -> 42 -> 21
    -> 11 -> 6 -> 3 and back for Atari frames). No batch norm, so ``embed`` does not depend on the batch.

    Shapes: x ``(B, C, H, W)`` in ``[0, 1]``, ``in_shape = (C, H, W)``; latents ``(B, latent_dim)``.
    """

    widths: tuple[int, ...] = (32, 64, 128, 256, 512)

    def __init__(self, in_shape: Sequence[int] = (4, 84, 84), latent_dim: int = 32, seed: int = 0) -> None:
        super().__init__(in_shape, latent_dim)
        if len(self.in_shape) != 3:
            raise ValueError(f"ConvVAE needs in_shape (channels, height, width), got {self.in_shape}")
        channels, height, width = self.in_shape
        sizes = [(height, width)]
        for _ in self.widths:
            h, w = sizes[-1]
            sizes.append(((h + 1) // 2, (w + 1) // 2))
        last = (self.widths[-1], *sizes[-1])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            encoder: list[nn.Module] = []
            for c_in, c_out in zip((channels, *self.widths[:-1]), self.widths):
                encoder += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.LeakyReLU(LEAKY_SLOPE)]
            encoder += [nn.Flatten(), nn.Linear(math.prod(last), 2 * latent_dim)]
            self.encoder = nn.Sequential(*encoder)
            decoder: list[nn.Module] = [nn.Linear(latent_dim, math.prod(last)), nn.Unflatten(1, last)]
            up_widths = (*self.widths[::-1], self.widths[0])  # 512, 256, 128, 64, 32, 32
            for i, (c_in, c_out) in enumerate(zip(up_widths[:-1], up_widths[1:])):
                (h_in, w_in), (h_out, w_out) = sizes[-1 - i], sizes[-2 - i]
                padding = (h_out - (2 * h_in - 1), w_out - (2 * w_in - 1))
                decoder += [nn.ConvTranspose2d(c_in, c_out, 3, stride=2, padding=1, output_padding=padding), nn.LeakyReLU(LEAKY_SLOPE)]
            decoder.append(nn.Conv2d(self.widths[0], channels, 3, padding=1))
            self.decoder = nn.Sequential(*decoder)
            self.reset_parameters()


@dataclass(frozen=True)
class VAEConfig:
    max_epochs: int = 300
    min_epochs: int = 0
    """No early stop before this many epochs: the held-out loss is not monotone early on (measured on the
    gridworld's fusion states: it falls to 51 nats, climbs to 86 by epoch 30 while the encoder starts to
    use its latent, then falls to 14.5 by epoch 100), so a stop there would keep a collapsed VAE."""
    patience: int = 10
    """Stop once the held-out loss has not improved for this many epochs; the best epoch's weights stay."""
    val_fraction: float = 0.1
    """States held out (never trained on) for early stopping and the quality figures."""
    batch_size: int = 128
    lr: float = 1e-3
    beta: float = 1.0
    kl_warmup_epochs: int = 0
    """KL warm-up (Bowman et al. 2016; Sønderby et al. 2016): epoch ``e < kl_warmup_epochs`` weighs the KL
    by ``beta * e / kl_warmup_epochs`` (the first epoch trains an autoencoder), so the encoder learns to
    use its latent before the prior pulls it back; later epochs train the objective itself. The held-out
    loss is always read at the full ``beta``, and only epochs after the warm-up (or the last one) are
    candidates for the best weights. On food court frames warm-up alone did not keep the latent (at beta
    1 it collapsed in the first epoch with a KL weight, whatever the warm-up); the food court preset pairs
    it with beta 0.1 (`runtime.study.budgets`)."""
    max_states: int | None = None
    """Fit on a seeded subsample of at most this many states (None: all). The image VAE costs about 0.5
    GFLOP per state and epoch (forward and backward), so Atari budgets fit it on a subsample; every
    state is still embedded."""
    seed: int = 0
    """Seeds the split, the shuffling and the reparameterisation noise when `fit_vae` gets no generator."""


CHUNK = 1024
"""States per forward pass where a whole set is encoded (memory: the image VAE's first feature map alone
is 225 KB a state)."""

ACTIVE_UNIT_VARIANCE = 0.01
"""A latent unit is active when its posterior mean varies across states by more than this (Burda et
al. 2016): an inactive unit carries nothing about the state."""


def vae_quality(vae: VAE, observations: Tensor, reference: Tensor) -> dict[str, float]:
    """How much of the state the frozen latent keeps, on ``observations`` ``(n, *in_shape)``:

    * ``recon``: the Bernoulli cross-entropy of decoding the posterior mean, summed per state;
    * ``mean_image``: the same for the per-pixel mean of ``reference`` (the training states), the
      baseline a collapsed VAE falls to;
    * ``kl``: the mean KL to the prior, in nats; ``active_units``: units whose posterior mean varies
      by more than `ACTIVE_UNIT_VARIANCE`;
    * ``collapsed``: 1.0 when no unit is active or decoding does no better than the mean image.
    """
    was_training = vae.training
    vae.eval()
    with torch.no_grad():
        logits, mu, logvar = vae(observations)
        recon = F.binary_cross_entropy_with_logits(logits, observations, reduction="none").flatten(1).sum(1).mean()
        mean = reference.mean(dim=0, keepdim=True).clamp(1e-6, 1 - 1e-6).expand_as(observations)
        baseline = F.binary_cross_entropy(mean, observations, reduction="none").flatten(1).sum(1).mean()
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=1).mean()
        active = int((mu.var(dim=0) > ACTIVE_UNIT_VARIANCE).sum()) if len(mu) > 1 else 0
    vae.train(was_training)
    collapsed = active == 0 or float(recon) >= float(baseline)
    return {"recon": float(recon), "mean_image": float(baseline), "kl": float(kl), "active_units": float(active),
            "collapsed": float(collapsed)}


def fit_vae(
    vae: VAE,
    observations: Tensor,
    config: VAEConfig,
    generator: torch.Generator | None = None,
    progress: Callable[[int, float], None] | None = None,
    unit: Callable[[Tensor], Tensor] | None = None,
) -> dict[str, float]:
    """Train ``vae`` on ``observations`` ``(n, *in_shape)`` (float in ``[0, 1]``) with Adam on `VAE.loss`
    until the held-out loss stops improving (``config.patience`` epochs, after at least ``min_epochs``,
    at most ``max_epochs``), keep
    the best epoch's weights, and set the latent standardisation (``z_loc``, ``z_scale``) from the
    training states.

    ``generator`` (a CPU generator; built from ``config.seed`` when None) drives the split, the
    shuffling and the reparameterisation noise, so the global RNG is not used. ``progress`` is called
    after every epoch with ``(epoch, held-out loss)``. The VAE's previous train/eval mode is restored.
    ``unit`` turns stored observations (e.g. uint8 frames) into that float input; it is applied to the
    held-out and training states once they are chosen (``config.max_states`` of them at most).
    Returns ``{"loss": best held-out loss, "epochs": epochs run, **vae_quality(held-out states)}``.
    """
    n = observations.shape[0]
    if n == 0:
        raise ValueError("fit_vae needs at least one observation")
    if unit is None and not observations.is_floating_point():
        raise ValueError(f"fit_vae needs float observations in [0, 1] (or `unit`), got dtype {observations.dtype}")
    if generator is None:
        generator = torch.Generator().manual_seed(config.seed)
    order = torch.randperm(n, generator=generator, device=generator.device).to(observations.device)
    if config.max_states is not None and n > config.max_states:
        order, n = order[:config.max_states], config.max_states
    n_val = int(n * config.val_fraction) if n * config.val_fraction >= 1 else 0
    val, train = observations[order[:n_val]], observations[order[n_val:n]]
    if unit is not None:
        val, train = unit(val), unit(train)
    if n_val == 0:
        val = train  # too few states to hold any out: stop on the training loss
    with torch.no_grad():
        vae.mean_image.copy_(train.mean(dim=0))
    optimizer = torch.optim.Adam(vae.parameters(), lr=config.lr)
    was_training = vae.training
    best_loss, best_state, since_best, epochs = float("inf"), copy.deepcopy(vae.state_dict()), 0, 0
    for epoch in range(config.max_epochs):
        vae.train()
        beta = config.beta * min(1.0, epoch / config.kl_warmup_epochs) if config.kl_warmup_epochs else config.beta
        for idx in torch.randperm(len(train), generator=generator, device=generator.device).split(config.batch_size):
            loss = vae.loss(train[idx.to(train.device)], beta, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        vae.eval()
        with torch.no_grad():  # eval mode: decodes the posterior mean, no noise
            val_loss = sum(vae.loss(chunk, config.beta).item() * len(chunk) for chunk in val.split(CHUNK)) / len(val)
        epochs = epoch + 1
        if progress is not None:
            progress(epoch, val_loss)
        if epoch < min(config.kl_warmup_epochs, config.max_epochs - 1):
            continue  # still warming up: not a candidate (the last epoch always is)
        if val_loss < best_loss:
            best_loss, best_state, since_best = val_loss, copy.deepcopy(vae.state_dict()), 0
        else:
            since_best += 1
            if since_best >= config.patience and epochs >= config.min_epochs:
                break
    vae.load_state_dict(best_state)
    with torch.no_grad():
        mu = torch.cat([vae.encode(chunk)[0] for chunk in train.split(CHUNK)])
        vae.z_loc.copy_(mu.mean(dim=0))
        std = mu.std(dim=0).nan_to_num(1.0) if len(mu) > 1 else torch.ones_like(mu[0])
        # Only active units are scaled: dividing an inactive unit by its tiny spread would hand the state node
        # (and an attacker) an amplified copy of noise. Measured at the cpu budget with a collapsed 15-epoch
        # VAE: scaling every unit took KPR (high) under FGSM from ~the no-state ablation's 0.90 to 0.26.
        vae.z_scale.copy_(torch.where(std.pow(2) > ACTIVE_UNIT_VARIANCE, std, torch.ones_like(std)))
    vae.train(was_training)
    return {"loss": best_loss, "epochs": float(epochs), **vae_quality(vae, val, train)}
