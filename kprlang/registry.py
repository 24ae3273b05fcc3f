"""The one registry of names that the language, the checker, the runtime and the report share.

Everything a `.kpr` file may name outside its own declarations lives here, as plain torch-free data:
the environments (their vocabularies, `kprlang.vocab`), the learners (and the environments each is
implemented for), the methods a study compares (their labels and the inputs they read), the attacks,
the attack targets, the budgets, and the network architectures a checkpoint's bare state dict may be
read as. The checker validates a file against these tables, the runtime
looks its implementations up by the same keys (and a test holds the two in step), and the report
takes its labels from here.
"""

from __future__ import annotations

import importlib.metadata
from typing import Literal

from pydantic import BaseModel, ConfigDict

from kprlang.vocab import FOODCOURT, GOALGRID, RIVERRAID, ROADRUNNER, SPACEINVADERS, EnvVocab, Param


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True)


ENVIRONMENTS: dict[str, EnvVocab] = {v.name: v for v in (GOALGRID, ROADRUNNER, RIVERRAID, SPACEINVADERS, FOODCOURT)}
"""The built-in environments. Others come from a file's own `env` declaration or from an installed
package's `ENTRY_POINT_GROUP` entry point (`entry_point_vocab`)."""

ENTRY_POINT_GROUP = "kprlang.environments"
"""The entry point group through which an installed package gives an environment's vocabulary: the entry's
name is the env's name in a .kpr file, its object an `EnvVocab` (or a function of no argument returning
one). `kprc check` imports the entry's module only (`importlib.metadata`), so that module must be cheap and
torch-free: plain data, no import of the environment itself.

In ``pyproject.toml``::

    [project.entry-points."kprlang.environments"]
    cartpole = "mypkg.kpr_vocab:CARTPOLE"
"""


class EntryPointError(Exception):
    """An entry point of `ENTRY_POINT_GROUP` that does not give a valid vocabulary; the message names it."""


def entry_point_names() -> tuple[str, ...]:
    """The env names installed packages give through `ENTRY_POINT_GROUP` (none is imported)."""
    return tuple(sorted({ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}))


def entry_point_vocab(name: str) -> EnvVocab | None:
    """The vocabulary an installed package gives for env ``name``, None when none does; EntryPointError
    when its entry point fails to import, gives something else than an `EnvVocab`, or one of another
    name, or when two packages give the name."""
    found = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    if not found:
        return None
    where = ", ".join(f"'{ep.name} = {ep.value}'" + (f" (package {ep.dist.name})" if ep.dist else "") for ep in found)
    if len({ep.value for ep in found}) > 1:
        raise EntryPointError(f"two entry points of group {ENTRY_POINT_GROUP} give env {name}: {where}")
    try:
        obj = found[0].load()
        if callable(obj) and not isinstance(obj, EnvVocab):
            obj = obj()
    except Exception as e:  # noqa: BLE001 - a third party's module: whatever it raises is reported
        raise EntryPointError(f"entry point {where} fails: {type(e).__name__}: {e}") from None
    if not isinstance(obj, EnvVocab):
        raise EntryPointError(f"entry point {where} gives a {type(obj).__name__}, not a kprlang.vocab.EnvVocab")
    if obj.name != name:
        raise EntryPointError(f"entry point {where} gives the vocabulary of env '{obj.name}', not '{name}'")
    return obj


class Learner(_Frozen):
    name: str
    options: tuple[Param, ...]
    """What ``train(NAME, key=value, ...)`` accepts."""
    envs: tuple[str, ...]
    """The environments the runtime implements this learner for (an adapter and a trainer exist)."""
    doc: str = ""


_LEARNER_OPTIONS = (
    Param(name="lr", type="float", min=0.0, max=1.0),
    Param(name="gamma", type="float", min=0.0, max=1.0),
    Param(name="seed", type="int", min=0, max=2**31 - 2),
)
"""The options every learner takes besides its budget (steps or frames)."""

LEARNERS: dict[str, Learner] = {
    learner.name: learner
    for learner in (
        Learner(
            name="dqn",
            options=(Param(name="steps", type="int", min=1, max=10**12, doc="environment steps (all parallel envs together)"),
                     Param(name="init", type="choice", values=("scratch", "bc"),
                           doc="`bc`: first clone the env's scripted expert (cross-entropy on its "
                               "demonstrations, then DAgger rounds), then refine with DQN (the paper's food court recipe)"),
                     Param(name="demos", type="int", min=1, max=10**6,
                           doc="expert episodes cloned with init = bc (default: the budget's)"),
                     *_LEARNER_OPTIONS),
            envs=("goalgrid", "foodcourt"),
            doc="DQN (Mnih et al. 2015), runtime/learn/dqn.py; init = bc: runtime/learn/bc.py",
        ),
        Learner(
            name="ppo",
            options=(Param(name="frames", type="int", min=1, max=10**12, doc="emulator frames (the paper: 10M)"),
                     *_LEARNER_OPTIONS),
            envs=("roadrunner", "riverraid", "spaceinvaders"),
            doc="PPO (Schulman et al. 2017) as CleanRL's ppo_atari, the paper's Atari learner, runtime/learn/ppo.py",
        ),
    )
}


def runnable_envs() -> tuple[str, ...]:
    """The environments `kprc run` can train and evaluate: those some learner is implemented for."""
    return tuple(e for e in ENVIRONMENTS if any(e in lr.envs for lr in LEARNERS.values()))


class Attack(_Frozen):
    name: str
    label: str
    gradient: bool
    """Whether it differentiates its victim (a rule-based victim has no gradient)."""


ATTACKS: dict[str, Attack] = {
    a.name: a
    for a in (
        Attack(name="fgsm", label="FGSM", gradient=True),
        Attack(name="pgd", label="PGD", gradient=True),
        Attack(name="jitter", label="Jitter", gradient=True),
        Attack(name="square", label="Square", gradient=False),
        Attack(name="learned", label="Learned", gradient=True),
    )
}
"""The evaluation's attacks. ``learned`` is a learned adversary (PA-AD's director and actor, Sun et al.
2022): trained by RL against each victim, with the victim frozen, to minimise its return
(`runtime.attacks.learned`); the others are the paper's per-step attacks (appendix D)."""

PAPER_ATTACKS: tuple[str, ...] = ("fgsm", "pgd", "jitter", "square")
"""The paper's attacks (appendix D): those a user's env evaluates under where its declaration names none."""

Input = Literal["main", "ensemble", "adversarial", "aux", "state"]
"""What a method's decisions read: the main policy, the ensemble's other seeds, the adversarially trained
policy, the auxiliary policies, the state encoder (the VAE)."""


class Method(_Frozen):
    name: str
    """The key in results (``Row.method``)."""
    label: str
    """How the report names it; ``{level}`` is the knowledge level, ``{ensemble_size}`` the budget's."""
    reads: tuple[Input, ...]
    gradient_path: tuple[Input, ...]
    """What an adaptive (``target = self``) attack differentiates through."""
    selected_by: str
    """The `experiment { methods = [...] }` name that turns it on."""
    per_level: bool = False
    """One row per knowledge level (KPR) rather than one for the study."""
    beyond_paper: bool = False
    """Not one of the paper's methods: run only where `experiment { methods = [...] }` lists it."""
    knowledge: bool = False
    """Decides through the formulas (a KPR network): what the study's headline asks about."""

    def label_for(self, level: str | None, ensemble_size: int) -> str:
        text = self.label.format(level=level, ensemble_size=ensemble_size)
        return f"{text} [beyond the paper]" if self.beyond_paper else text


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(name="main", label="main policy", reads=("main",), gradient_path=("main",), selected_by="main"),
        Method(name="ensemble", label="ensemble ({ensemble_size} seeds)", reads=("main", "ensemble"),
               gradient_path=("main", "ensemble"), selected_by="ensemble"),
        Method(name="adversarial", label="adversarial training", reads=("adversarial",),
               gradient_path=("adversarial",), selected_by="adversarial"),
        Method(name="distillation", label="policy distillation", reads=("main",), gradient_path=(),
               selected_by="distillation"),
        Method(name="mlp_fusion", label="MLP fusion", reads=("aux",), gradient_path=("aux",), selected_by="mlp_fusion"),
        Method(name="kpr", label="KPR ({level})", reads=("aux", "state"), gradient_path=("aux", "state"),
               selected_by="kpr", per_level=True, knowledge=True),
        Method(name="kpr_no_state", label="KPR ({level}, no state node)", reads=("aux",), gradient_path=("aux",),
               selected_by="kpr", knowledge=True),
        Method(name="kpr_at", label="KPR ({level}, adversarially trained fusion)", reads=("aux", "state"),
               gradient_path=("aux", "state"), selected_by="kpr_at", per_level=True, beyond_paper=True,
               knowledge=True),
        Method(name="kpr_members", label="KPR ({level}, the ensemble as TM's leaf)", reads=("main", "ensemble", "aux"),
               gradient_path=("main", "ensemble", "aux"), selected_by="kpr_members", per_level=True,
               beyond_paper=True, knowledge=True),
    )
}
"""Every row a study can hold, in report order. The distilled student is its own network: its gradient
path is its own weights, not an input. ``kpr_at`` is KPR's network (same graphs, state node and
initialisation) fitted on the fusion data plus those states attacked against the main policy (PGD at the
study's eps), each labelled with the clean state's action; its own row, beside KPR's. ``kpr_members`` is
KPR's network without the state node whose main task node is a leaf carrying the ensemble's mean action
distribution (the main policy and its other seeds), dropped for the learned embedding on half the
training states. A ``beyond_paper`` method's label says so in every table and figure."""

METHOD_NAMES: tuple[str, ...] = tuple(dict.fromkeys(m.selected_by for m in METHODS.values()))
"""What `experiment { methods = [...] }` may list."""

METHOD_ROWS: dict[str, str] = {
    m.name: f"'{m.name}' is a row that '{m.selected_by}' runs beside its own: list '{m.selected_by}'"
    for m in METHODS.values() if m.name != m.selected_by}
"""Rows a study holds that no name turns on alone (KPR's no-state ablation runs wherever ``kpr`` is
listed): the hint a file that lists one gets."""

DEFAULT_METHODS: tuple[str, ...] = tuple(dict.fromkeys(m.selected_by for m in METHODS.values() if not m.beyond_paper))
"""What a study runs where the file lists no methods: the paper's."""

TARGETS: dict[str, str] = {
    "main": "the perturbation is computed on the main policy and fed to every method (the paper)",
    "self": "adaptive: computed on each method's own differentiable path",
}

ATTACK_PROTOCOLS: dict[str, str] = {
    "paper": "appendix D: PGD and Jitter 10 steps of eps/4 from one random start, Square 100 queries",
    "pgd50": "PGD 50 steps of eps/20 from one random start (the 50-step PGD of SA-DQN's evaluation); Jitter "
             "and Square as in the paper",
    "pgd50_restarts": "pgd50 from 5 random starts, each decision taking the first start that changes the "
                      "victim's action, else the one of highest loss",
}
"""How hard the evaluation's attacks try (`experiment { protocol = NAME }`): the settings of each,
`runtime.attacks.PROTOCOLS`. PGD's step size is 2.5 eps / steps (Madry et al.), the paper's eps/4 at 10."""

FUSION_DATA: dict[str, str] = {
    "greedy": "the states of the main policy's greedy episodes (eq. 7 read literally)",
    "epsilon": "the states of epsilon-greedy main-policy episodes (a random action with probability 0.1)",
    "noise": "the states visited when the main policy acts on uniformly noised observations (|noise| <= eps)",
}
"""How the fusion models' training states are collected; every state is labelled with the main policy's
greedy action on the clean observation."""

BUDGETS: dict[str, str] = {
    "smoke": "about a minute: what the tests run",
    "cpu": "tables 1/2 and figure 4 on a 2-core machine (the default)",
    "full": "cpu at 3 seeds (confidence intervals across them) plus the eps sweep",
    "paper": "the paper's evaluation episode counts, with the eps sweep, at 3 seeds",
    "long": "Atari only: policies trained to where the attacks bite (122,880 agent steps), 20 episodes a cell, eps 0.01 too",
}

BUDGET_FAMILIES: dict[str, tuple[str, ...]] = {"long": ("atari",)}
"""Budgets that only some env families have (the runtime's `runtime.study.budgets.FAMILIES` keys); every other
budget is a preset of every family."""


class NetworkArch(_Frozen):
    """A policy network architecture that ``checkpoint("file.pt", arch = NAME)`` names for a bare state
    dict (a file written by ``torch.save(model.state_dict())``, such as CleanRL's)."""

    name: str
    doc: str
    layouts: tuple[str, ...]
    """The state-dict layouts the runtime reads for it (`runtime.policy.foreign`), told apart by their key names."""


NETWORK_ARCHS: dict[str, NetworkArch] = {
    a.name: a
    for a in (
        NetworkArch(
            name="nature_cnn",
            doc="the Nature DQN network (Mnih et al. 2015): conv 32 8x8 stride 4, conv 64 4x4 stride 2, conv 64 3x3 "
                "stride 1, Linear 512, a ReLU after each, then Linear to the logits; channel-first images of at "
                "least 36 px",
            layouts=("CleanRL dqn_atari: network.0, .2, .4 (convs), .7 (512), .9 (Q-values); frames / 255 inside",
                     "CleanRL ppo_atari: network.0, .2, .4, .7, then actor (logits); critic ignored; frames / 255 inside",
                     "kprc's own nature_cnn: 0.0, 0.2, 0.4, 1, 3; unit-float input"),
        ),
        NetworkArch(
            name="mlp",
            doc="flatten, then Linear + ReLU per hidden layer, then Linear to the logits (widths read from the file)",
            layouts=("CleanRL dqn: network.0, .2, .4 (Q-values; from .1 after a leading Flatten); raw observations",
                     "kprc's own mlp: 1, 3, 5, ...; unit-float input"),
        ),
        NetworkArch(
            name="tanh_mlp",
            doc="flatten, then Linear + Tanh per hidden layer, then Linear to the logits (widths read from the file)",
            layouts=("CleanRL ppo: actor.0, .2, .4 (logits); critic ignored; raw observations",),
        ),
    )
}
"""What ``checkpoint(..., arch = NAME)`` may name; `runtime.policy.foreign.ARCH_LAYOUTS` reads each (a test
holds the two in step). Our own checkpoints and Stable-Baselines3 zips carry their architecture."""

CHECKPOINT_OPTIONS: tuple[Param, ...] = (
    Param(name="arch", type="str", doc="the architecture of a bare state dict: a `NETWORK_ARCHS` name"),
)
"""The named arguments of ``checkpoint("path", ...)``."""

CHECKPOINT_ZIP_SUFFIX = ".zip"
"""How `kprc check` knows a Stable-Baselines3 model (it never opens the file): such a file carries its own
architecture, so ``arch`` on it is an error (E120). At run time the format is read from the content."""


SAMPLE_PARAMS: tuple[Param, ...] = (
    Param(name="formulas", type="int", min=1, max=10**6, doc="formulas in each draw (required)"),
    Param(name="tasks", type="int", min=1, max=10**6, doc="auxiliary tasks a draw's formulas mention in all"),
    Param(name="draws", type="int", default=5, min=1, max=100, doc="distinct subsets drawn"),
    Param(name="seed", type="int", default=0, min=0, max=2**31 - 2, doc="the draws' seed"),
)
"""The named arguments of ``rules NAME = sample(BASE, ...)`` (`kprlang.levels`)."""


def experiment_params(env: EnvVocab) -> tuple[Param, ...]:
    """The settings of an `experiment` block, with this environment's defaults."""
    return (
        Param(name="eps", type="float", default=env.eps, min=0.0, max=1.0, doc="L-inf radius of the attacks"),
        Param(name="eps_sweep", type="float", default=env.eps_sweep, min=0.0, max=1.0, is_list=True),
        Param(name="attacks", type="choice", values=tuple(ATTACKS), default=env.attacks, is_list=True, min_items=1),
        Param(name="methods", type="choice", values=METHOD_NAMES, default=DEFAULT_METHODS, is_list=True, min_items=1,
              not_values=METHOD_ROWS),
        Param(name="targets", type="choice", values=tuple(TARGETS), default=("main",), is_list=True, min_items=1),
        Param(name="episodes", type="int", default=None, min=1, max=10**7, doc="evaluation episodes per condition"),
        Param(name="budget", type="choice", values=tuple(BUDGETS), default="cpu"),
        Param(name="seed", type="int", default=0, min=0, max=2**31 - 2),
        Param(name="seeds", type="int", default=(), min=0, max=2**31 - 2, is_list=True,
              doc="study seeds, each a whole replicate (default: the budget's count, from `seed`)"),
        Param(name="fusion_data", type="choice", values=tuple(FUSION_DATA), default="greedy",
              doc="how the fusion models' training states are collected"),
        Param(name="levels", type="str", default=(), is_list=True, doc="rule sets, loosest knowledge first"),
        Param(name="protocol", type="choice", values=tuple(ATTACK_PROTOCOLS), default="paper",
              doc="how hard the evaluation's attacks try (steps, random starts, queries)"),
    )
