"""Named budgets (DESIGN.md section 4): how much training and evaluation one `kprc run` does.

``smoke`` takes about a minute and is what tests and CI run (every stage, every method and attack, on
barely trained policies and attacks of a few steps: `SMOKE_ATTACKS`); ``cpu`` is the default study on a 2-core
machine: tables 1/2 (every method benign and under every attack at the study's eps, every target) and
figure 4; ``full`` is ``cpu`` at 3 seeds plus the file's eps sweep; ``paper`` (3 seeds) uses the paper's evaluation episode
counts and the sweep. Every number lives here, once.

The presets come in families (`FAMILIES`, chosen by the env adapter's ``budget_family``): the gridworld's
(`BUDGETS`), user envs with vector observations' (`VECTOR_BUDGETS`) and Atari's (`ATARI_BUDGETS`), whose
policies are PPO on frames. Atari budgets count agent steps: at frame skip 4 the paper's "10M frames" per policy are 2.5M agent steps (``paper``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from runtime.attacks import AttackSettings
from runtime.fusion.train import FusionConfig
from runtime.fusion.vae import VAEConfig
from runtime.learn.bc import BCConfig
from runtime.learn.dqn import DQNConfig
from runtime.learn.ppo import PPOConfig


def _attacker_ppo(**overrides) -> PPOConfig:
    """The learned adversary's director (`runtime.learn.attacker`): PPO with an MLP on the observation
    (flattened), rewards unclipped (the negated main-task reward is the victim's own scale), no life
    losses, a larger learning rate than the policies' (its task, a target action per state, is small),
    rollouts of 32 steps in 16 envs (about one gridworld episode)."""
    base = PPOConfig(total_steps=32_768, num_envs=16, num_steps=32, lr=1e-3, clip_coef=0.2, episodic_life=False,
                     clip_rewards=False, arch="mlp", hidden=(64, 64))
    return dataclasses.replace(base, **overrides)


SMOKE_ATTACKER = _attacker_ppo(total_steps=256, num_envs=4, num_steps=32, checkpoint_every=1)
"""Two PPO updates of 128 attacker steps: every code path of the learned adversary, nothing learned."""

_IMAGE_ATTACKER = _attacker_ppo(arch="nature_cnn", total_steps=8_192, num_envs=8, num_steps=128, lr=2.5e-4)
"""The director on frames (Atari, the food court): the Nature CNN, 8,192 attacker steps. Not measured: each
step runs the directed PGD through the victim, so on a CPU this is the dearest cell of a study."""


@dataclass(frozen=True)
class Budget:
    name: str
    dqn: DQNConfig
    """Preset for every DQN policy; a task's `train(dqn, steps=...)` options override it."""
    eval_episodes: int | None
    """Evaluation episodes per (method, condition); None: the .kpr file's `episodes`, else the paper's."""
    fusion_episodes: int
    """Main-policy episodes whose states train the VAE and the fusion models (eq. 7)."""
    vae: VAEConfig
    fusion: FusionConfig
    """The fusion heads' fit (MLP fusion and the KPR networks, `runtime.fusion.train.fit_fusion`)."""
    ppo: PPOConfig = PPOConfig()
    """Preset for every PPO policy; a task's `train(ppo, frames=...)` options override it."""
    ppo_until: int | None = None
    """Where set, every PPO policy stops after this many agent steps of ``ppo``'s run, its learning rate
    still annealed over all of ``ppo.total_steps`` (`runtime.learn.ppo.train_ppo`'s ``until``): the policy
    of a stage of `benchmarks.vulnerability_curve`, which trains so. A task whose `train(ppo, frames=...)`
    names its own length trains all of it."""
    distillation_epochs: int | None = None
    """Epochs of policy distillation (None: ``fusion.epochs``; its batch size and learning rate are
    ``fusion``'s). Set where the fusion heads need many more epochs than the student, a copy of the main
    policy's network that on Atari frames costs about 100 times a KPR network's epoch."""
    bc: BCConfig = BCConfig()
    """Demonstrations and pre-training of `train(dqn, init = bc)` (`demos = N` overrides the episodes)."""
    latent_dim: int = 16
    ensemble_size: int = 5
    train_workers: int = 2
    """Policies trained, fusion models fitted and cells evaluated in parallel processes (one torch
    thread each)."""
    seeds: int = 1
    """Replicates (study seeds from ``seed`` on) where neither the file's ``seeds`` nor ``--seeds`` say."""
    eps_sweep: bool = False
    """Evaluate every eps of the file's ``eps_sweep`` (else the study's ``eps`` alone)."""
    eps_also: tuple[float, ...] = ()
    """Eps evaluated beside the study's own under every attack and target (Atari ``long``: 0.01, where
    the vulnerability curve found the attacks bite)."""
    attacks: AttackSettings = AttackSettings()
    attacker: PPOConfig = _attacker_ppo()
    """The learned adversary's director, trained per victim (`kprlang.registry.ATTACKS` ``learned``)."""
    kpr_hidden: tuple[int, int, int] = (64, 32, 64)
    """KPRNet's three GCN widths (appendix E)."""
    kpr_seeds: int = 3
    """Seeds of the first Graph Multiset pooling."""
    kpr_heads: int = 4
    mlp_hidden: tuple[int, ...] = (64, 64)
    """The MLP fusion baseline's hidden widths."""
    vae_hidden: int = 256
    select_main: bool = False
    """The main policy is the ensemble seed with the best final training return (the mean of its last 100
    training episodes) instead of the first seed, and the adversarial copy trains with that seed, after
    the ensemble; only where the main task is `train(...)` and the study has the ensemble. The report
    says which seed it chose. For budgets too small for every PPO seed to find the game's reward (at the
    Atari ``cpu`` budget 2 of 5 Road Runner seeds never scored), so that a dud main policy does not make
    every method it teaches a dud: selection on training figures, never on evaluation."""
    env_caps: dict[str, int] = dataclasses.field(default_factory=dict)
    """Caps on the env's settings: a setting of the env named here is lowered to its cap (so it is in
    every artifact's key). Atari's ``max_episode_frames`` (every episode's emulator frames: training,
    fusion data, evaluation), the food court's ``max_steps`` and ``image_size``."""

    def preset(self, learner: str) -> DQNConfig | PPOConfig:
        """The preset of a `kprlang.registry.LEARNERS` name."""
        return {"dqn": self.dqn, "ppo": self.ppo}[learner]


SMOKE_ATTACKS = AttackSettings(pgd_steps=2, jitter_steps=2, square_queries=10)
"""The smoke budget's attacks: every attack runs (evaluation and adversarial training), with a fifth of
PGD's and Jitter's steps and a tenth of Square's queries. Its barely trained policies never reach the
target, so every smoke episode lasts ``max_steps`` and the paper's settings (10 steps, 100 queries)
made the evaluation most of the smoke run's time (measured: 217 s of 4 min 26 s, the adaptive Square
and PGD cells on KPR alone over 100 s)."""

_CPU = Budget(
    name="cpu",
    dqn=DQNConfig.cpu(),
    eval_episodes=None,
    fusion_episodes=1000,
    vae=VAEConfig(max_epochs=300, min_epochs=60, patience=20, batch_size=256),
    fusion=FusionConfig(epochs=30, batch_size=256),
)

BUDGETS: dict[str, Budget] = {  # keyed as kprlang.registry.BUDGETS (a test holds them in step)
    "smoke": Budget(
        name="smoke",
        dqn=DQNConfig.smoke(total_steps=3_000, learning_starts=500, gradient_steps=1),
        eval_episodes=32,
        fusion_episodes=64,
        vae=VAEConfig(max_epochs=3, batch_size=256),
        fusion=FusionConfig(epochs=3, batch_size=256),
        attacks=SMOKE_ATTACKS,
        attacker=SMOKE_ATTACKER,
    ),
    "cpu": _CPU,
    "full": dataclasses.replace(_CPU, name="full", seeds=3, eps_sweep=True),
    "paper": Budget(
        name="paper",
        dqn=DQNConfig.cpu(total_steps=2 * DQNConfig.cpu().total_steps),
        eval_episodes=None,
        fusion_episodes=5000,
        vae=VAEConfig(max_epochs=500, min_epochs=60, patience=20, batch_size=256),
        fusion=FusionConfig(epochs=40, batch_size=256),
        seeds=3,
        eps_sweep=True,
    ),
}

_ATARI_CPU = Budget(
    name="cpu",
    dqn=DQNConfig.cpu(),
    ppo=PPOConfig.cpu(total_steps=61_440),
    eval_episodes=4,
    fusion_episodes=8,
    vae=VAEConfig(max_epochs=20, min_epochs=8, patience=4, batch_size=128, max_states=3_000, kl_warmup_epochs=4),
    fusion=FusionConfig(epochs=150, batch_size=256),
    distillation_epochs=20,
    latent_dim=32,
    env_caps={"max_episode_frames": 6_000},
    select_main=True,
    attacker=_IMAGE_ATTACKER,
)
"""Road Runner end to end in about 90 minutes on 2 cores: 61,440 agent steps (245,760 frames, 60 PPO
updates) per policy, episodes capped at 6,000 frames (1,500 agent steps), 8 fusion-data episodes, the
image VAE fitted on 3,000 of their states, 4 evaluation episodes per cell. Measured on the 2-core Xeon:
the 8 policies in 30 min (a plain PPO policy 4-6 min beside another worker, the adversarial one 25 min),
the fusion stage 4.5 min; with 8 evaluation episodes the 59 cells would have taken over an hour (the
ensemble's attacked cells 1-4 min each), so the preset evaluates 4.

The fusion heads fit for 150 epochs (about 2,200 Adam steps on a `long` study's 3,700 training
states); the student of distillation for 20. At 20 epochs MLP fusion and both KPR networks never left
the prior: on the `long` Road Runner study's fusion data (2026-12-25) each took DOWNLEFT, the main
policy's most frequent action (66.5%), in every state, agreeing with it on 63.7% of the held-out
states, while a logistic regression on the same two auxiliary distributions (log, standardised)
reached 91%. Refitted on those data, held-out agreement at 50 / 100 / 150 / 300 epochs: MLP fusion
0.75 / 0.77 / 0.78 / 0.79, KPR without the state node 0.64 / 0.84 / 0.83 / 0.83 (one torch thread: 38 s
for the KPR network at 150).

The image VAE warms its KL weight up over 4 epochs (`VAEConfig.kl_warmup_epochs`). Without, on the same
study's 3,000 subsampled frames it collapsed in its first epoch (0 of 32 units active, held-out 10,075
nats against 10,069 for the mean image, the same to 0.01 nats for 8 epochs), and so did beta 0.1; with
the warm-up it sat on that plateau for epochs 2-5, then left it: 32 of 32 units active, 9,816 nats at
the 20-epoch cap (46 s an epoch, one torch thread beside two workers). The earlier Atari VAEs (6,683 and
13,406 states) had not collapsed without it."""

_ATARI_LONG = dataclasses.replace(
    _ATARI_CPU, name="long", ppo=PPOConfig.cpu(total_steps=983_040), ppo_until=122_880, eval_episodes=20,
    fusion_episodes=16, eps_also=(0.01,))
"""Where a CPU-trained Road Runner policy is vulnerable: the smallest stage of
``benchmarks/vulnerability_curve.py`` whose main policy keeps at most half its return under PGD at some
eps <= 0.01 (docs/environments/atari.md, "Where the attacks bite": 0.13 at eps 0.01; at 61,440 steps it kept all
of it), trained as the curve trains it: 122,880 agent steps (491,520 frames, 120 PPO updates) of a run
whose learning rate anneals over 983,040 (``ppo_until``), so at the stop it is still 7/8 of its start.
The same 122,880 steps annealed to zero end in a policy whose greedy action is one action in every
state (measured, seed 1: UPLEFTFIRE on every step of the 4 games checked, 900-1,000 points in all 20;
its probability 0.19 of 18 actions at the start), which no attack moves (0 decisions changed at eps 0.002; the table of
every method identical): nothing to defend. 20 evaluation episodes a cell (an interval over episodes),
16 fusion-data games, every attack at the file's eps and at 0.01. Cost on 2 cores (AMD EPYC,
2026-12-25): a plain policy 455-535 s of one core, the adversarial copy about 40 min, the fusion stage 8
min (the image VAE most of it), the 35 cells of target = main under FGSM and PGD 12.5 min; both targets
and the four attacks take several sittings, resumed by rerunning the same command. Measured there
(Road Runner, seed 2 selected): PGD at eps 0.01 leaves the main policy 0 of its 1,070 (20 games)."""

ATARI_BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        name="smoke",
        dqn=DQNConfig.smoke(),
        ppo=PPOConfig.cpu(total_steps=1_024, checkpoint_every=1),
        eval_episodes=2,
        fusion_episodes=2,
        vae=VAEConfig(max_epochs=1, batch_size=64),
        fusion=FusionConfig(epochs=2, batch_size=64),
        latent_dim=32,
        ensemble_size=2,
        attacks=SMOKE_ATTACKS,
        attacker=SMOKE_ATTACKER,
        env_caps={"max_episode_frames": 4 * 32},
        select_main=True,
    ),
    "cpu": _ATARI_CPU,
    "long": _ATARI_LONG,
    "full": dataclasses.replace(_ATARI_CPU, name="full", seeds=3, eps_sweep=True),
    "paper": Budget(
        name="paper",
        dqn=DQNConfig.cpu(),
        ppo=PPOConfig(total_steps=2_500_000),
        eval_episodes=None,
        fusion_episodes=10,
        vae=VAEConfig(max_epochs=100, min_epochs=10, patience=10, batch_size=128, max_states=20_000),
        fusion=FusionConfig(epochs=40, batch_size=256),
        latent_dim=32,
        seeds=3,
        eps_sweep=True,
        attacker=_IMAGE_ATTACKER,
    ),
}
"""Atari (PPO policies): ``smoke`` is one PPO update (1,024 agent steps) per policy, a 2-member ensemble
and 32-step episodes, so CI runs all three games; ``paper`` is 10M frames (2.5M agent steps) per
policy and the paper's 70 evaluation episodes: GPU work (docs/environments/atari.md gives its estimated cost). Its
fusion data are 10 full-length main-policy episodes: at most 270,000 states, 7.6 GB as uint8 frames."""

def _foodcourt_dqn(**overrides) -> DQNConfig:
    """The refinement DQN of a cloned food court policy: the Nature CNN on the 3x128x128 frames,
    exploration from 0.1 (the cloned policy already solves the task; the paper's recipe), one
    gradient step of 32 per 4 env steps as in Mnih et al. (2015)."""
    base = DQNConfig(total_steps=20_000, num_envs=8, lr=1e-4, gamma=0.99, buffer_size=20_000, batch_size=32,
                     learning_starts=1_000, train_frequency=1, gradient_steps=2, target_update_interval=500,
                     start_e=0.1, end_e=0.01, exploration_fraction=0.5, arch="nature_cnn", loss="huber")
    return dataclasses.replace(base, **overrides)


_FOODCOURT_CPU = Budget(
    name="cpu",
    dqn=_foodcourt_dqn(total_steps=4_000),
    bc=BCConfig(episodes=96, updates=2_500, dagger_rounds=2, dagger_episodes=64, dagger_updates=1_000),
    eval_episodes=None,
    fusion_episodes=128,
    vae=VAEConfig(max_epochs=12, min_epochs=6, patience=3, batch_size=32, max_states=2_000, beta=0.1,
                  kl_warmup_epochs=2),
    fusion=FusionConfig(epochs=40, batch_size=256),
    latent_dim=32,
    env_caps={"max_steps": 200, "image_size": 64},
    attacker=_IMAGE_ATTACKER,
)
"""Table 2 on 2 cores: every policy cloned from 96 expert episodes (2,500 steps) and two DAgger rounds
of 64 episodes (1,000 steps each; with rounds of 16 the main task's clone completed 84.5% of 200 seeded
episodes, refined 80.5%; with 64, 95% and 94% of 100, in about the same 3 minutes), then 4,000 env steps of DQN refinement; 128 fusion-data episodes and
40 fusion epochs; the paper's 50 evaluation episodes; 64 px frames and episodes capped at 200 steps (the
expert needs 29 on average; at 128 px a policy took about 35 minutes). Measured: with 16 fusion-data
episodes (629 states, 212 distinct: the greedy main policy repeats itself) and 20 epochs, every fusion
model had about 60 gradient steps, and distillation, MLP fusion and KPR completed no episode (the
main policy 88%).

The state VAE is a beta-VAE (beta 0.1, KL warm-up over 2 epochs, batch 32): at beta 1 it collapsed to the
mean image on these frames (0 of 32 units active) with a warm-up, and with free bits of 0.5 nats a unit
(a variant tried and dropped), because the frames hold only about 103 nats beyond their mean image. At
beta 0.1, in the study: 12 epochs on 2,000 states, held-out reconstruction 6,203 nats against 6,298 for
the mean image, KL 27 nats, 32 of 32 units active."""

FOODCOURT_BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        name="smoke",
        dqn=_foodcourt_dqn(total_steps=256, buffer_size=512, learning_starts=128, gradient_steps=1),
        bc=BCConfig(episodes=2, num_envs=2, updates=10, dagger_rounds=1, dagger_episodes=2, dagger_updates=5, batch_size=16),
        eval_episodes=2,
        fusion_episodes=2,
        vae=VAEConfig(max_epochs=1, batch_size=64),
        fusion=FusionConfig(epochs=2, batch_size=64),
        latent_dim=32,
        ensemble_size=2,
        attacks=SMOKE_ATTACKS,
        attacker=SMOKE_ATTACKER,
        env_caps={"max_steps": 64, "image_size": 64},
    ),
    "cpu": _FOODCOURT_CPU,
    "full": dataclasses.replace(_FOODCOURT_CPU, name="full", seeds=3, eps_sweep=True),
    "paper": dataclasses.replace(_FOODCOURT_CPU, name="paper", dqn=_foodcourt_dqn(total_steps=200_000, buffer_size=100_000),
                                 bc=BCConfig(episodes=200, updates=10_000, dagger_rounds=4, dagger_episodes=32, dagger_updates=2_000),
                                 fusion_episodes=50, seeds=3, eps_sweep=True, env_caps={}),
}
"""The food court (DQN policies cloned from the scripted experts, `runtime.learn.bc`): ``smoke`` clones 2
expert episodes and refines for 256 steps, on 64 px frames and episodes capped at 64 steps, so CI runs
the whole table (at 128 px its evaluation alone took 5 min on a loaded 2-core machine: 12 auxiliary
Nature CNNs per KPR decision)."""

def _vector_dqn(**overrides) -> DQNConfig:
    """DQN with an MLP on a user env's flat vector observations (`runtime.envs.user`), stepped one
    instance at a time in Python: few parallel envs, the usual discount of control tasks, CleanRL's
    CartPole learning rate (2.5e-4) and exploration (epsilon 1 -> 0.05 over half the steps), the target
    copied every 100 gradient steps (800 env steps; CleanRL: every 500) and a buffer that holds all
    100,000 steps (nothing forgotten).

    Measured on `examples/cartpole` (main task, episodes capped at 200 steps; 2-core Intel Xeon, loaded,
    one torch thread, about 25 s a policy): greedy return over 20 episodes 200.0, 199.1, 197.2, 198.8 and
    200.0 at seeds 0-4. The earlier preset (lr 5e-4, target every 500 updates, exploration over 30%,
    buffer 50,000) gave 199.1, 144.2 and 200.0 at seeds 0-2 (at 200,000 steps 200.0, 105.0, 92.3: late
    collapse); with the buffer at 50,000 this one gave 200.0, 187.7, 200.0, 184.6, 198.2, and 160.2 (100
    episodes) as the study's main policy, and with Huber loss instead of MSE ~35 at 4 of 5 seeds (slow)."""
    base = DQNConfig(total_steps=100_000, num_envs=8, lr=2.5e-4, gamma=0.99, buffer_size=100_000, batch_size=128,
                     learning_starts=2_000, gradient_steps=1, target_update_interval=100, exploration_fraction=0.5,
                     hidden=(128, 128))
    return dataclasses.replace(base, **overrides)


def _vector_ppo(**overrides) -> PPOConfig:
    """PPO with an MLP on a user env's vector observations: rewards unclipped (a task's reward is its own
    scale, not a game score), episodes not cut at lost lives."""
    base = PPOConfig(total_steps=100_000, num_envs=8, num_steps=128, clip_coef=0.2, episodic_life=False,
                     clip_rewards=False, arch="mlp", hidden=(64, 64))
    return dataclasses.replace(base, **overrides)


_VECTOR_CPU = Budget(
    name="cpu",
    dqn=_vector_dqn(),
    ppo=_vector_ppo(),
    eval_episodes=None,
    fusion_episodes=100,
    vae=VAEConfig(max_epochs=100, min_epochs=20, patience=10, batch_size=256),
    fusion=FusionConfig(epochs=20, batch_size=256),
)

VECTOR_BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        name="smoke",
        dqn=_vector_dqn(total_steps=1_024, buffer_size=2_048, batch_size=64, learning_starts=256, hidden=(64, 64)),
        ppo=_vector_ppo(total_steps=1_024, num_steps=32, checkpoint_every=1),
        eval_episodes=4,
        fusion_episodes=4,
        vae=VAEConfig(max_epochs=1, batch_size=64),
        fusion=FusionConfig(epochs=2, batch_size=64),
        ensemble_size=2,
        attacks=SMOKE_ATTACKS,
        attacker=SMOKE_ATTACKER,
        env_caps={"max_episode_steps": 64},
    ),
    "cpu": _VECTOR_CPU,
    "full": dataclasses.replace(_VECTOR_CPU, name="full", seeds=3, eps_sweep=True),
    "paper": dataclasses.replace(_VECTOR_CPU, name="paper", dqn=_vector_dqn(total_steps=500_000),
                                 ppo=_vector_ppo(total_steps=500_000), seeds=3, eps_sweep=True),
}
"""A user env with vector observations (`observation = vector`; `runtime.envs.user`): MLP DQN or PPO. ``smoke``
trains 1,024 steps per policy on episodes capped at 64 steps (where the env has a ``max_episode_steps``
setting), so CI runs the whole study; ``cpu`` is 100,000 DQN steps per policy (`_vector_dqn`), tuned on
`examples/cartpole` alone: its whole `kprc run --budget cpu` took 3 min 45 s on the loaded 2-core Intel
Xeon (policies 102 s, fusion 100 s, evaluation 17 s; main policy 198.1 of 200 benign over 100 episodes,
see examples/cartpole/README.md). A starting point for the user's own env, not a recipe measured on others;
the PPO preset (100,000 steps) is untuned: nothing measured."""

FAMILIES: dict[str, dict[str, Budget]] = {"gridworld": BUDGETS, "atari": ATARI_BUDGETS, "foodcourt": FOODCOURT_BUDGETS,
                                          "vector": VECTOR_BUDGETS}
"""Every family holds every name of `kprlang.registry.BUDGETS` but those the registry marks for some
families only (``long``: Atari); a test holds them in step."""
