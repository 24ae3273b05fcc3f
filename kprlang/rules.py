"""The diagnostic codes: one `Rule` per code, all it means to a user in one place.

A rule has a stable code (``E`` an error, ``W`` a warning; ``W3xx`` are reported from a finished run,
`kprlang.formulas`), a name (``undefined-task``), a one-line summary of what it checks, and its
explanation: why it matters, how to fix what it reports, and a small file that triggers it with the same
file fixed. `kprc rules`, `kprc explain CODE`, SARIF's rule help (`kprlang.sarif`) and the docs site's
page per code (docs/_ext/kprdocs.py) all read `RULES`. ``tests/test_explanations.py`` compiles every
example, which must report its code, and every fixed file, which must check clean. Three rules have no
example file: E002 is about a file that cannot be read, and E005/E006 about files too large to show
(their golden cases generate them).

Where a code is reported: syntax (E001) in `kprlang.parser`; files and sizes (E002, E005, E006) in
`kprlang.compiler`; resolution (E003-E004, E1xx, W206-W208) in `kprlang.check`; the lints over resolved
rule sets (E111, W201-W205) as registered classes in `kprlang.lints`; W209 in
`kprlang.diagnostics.suppressed`; W3xx in `kprlang.formulas`.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, model_validator

Severity = Literal["error", "warning"]


class Rule(BaseModel):
    """One diagnostic code: what it checks (``summary``), why, how to fix it, and an example."""

    model_config = ConfigDict(frozen=True)

    code: str
    name: str
    summary: str
    """What the rule checks, in one line (lower case, no full stop): `kprc rules`, SARIF's short description."""
    why: str
    """Why the rule matters: what goes wrong if the file is left as it is."""
    fix: str
    """How to fix what it reports, in words."""
    example: str | None = None
    """A whole .kpr file that triggers the rule, or None where no short file can (E002, E005, E006)."""
    fixed: str | None = None
    """``example`` fixed: a file that checks clean."""
    files: tuple[str, ...] = ()
    """Files the example expects next to it (a checkpoint that exists), relative to it."""

    @property
    def severity(self) -> Severity:
        return "error" if self.code.startswith("E") else "warning"

    @model_validator(mode="after")
    def _both_or_neither(self) -> Rule:
        if (self.example is None) != (self.fixed is None):
            raise ValueError("a rule has both an example and its fixed file, or neither")
        return self


_ENV = "env goalgrid\n"
_MAIN = 'main TM "find the orange object" { reward = 10 * reach(color=orange) - 1 }\n'
_T1 = 'task T1 "find the star" { reward = 10 * reach(shape=star) - 1 }\n'
_T2 = 'task T2 "avoid the O" { reward = -10 * reach(letter=O) - 1 }\n'
_HEAD = _ENV + _MAIN + _T1
"""The start of most examples: the gridworld, its main task and one auxiliary task."""
_R1 = "rules high { r1: TM -> T1 }\n"


def _main_with(policy: str) -> str:
    """`_MAIN` with ``policy = POLICY`` beside its reward."""
    return f'main TM "find the orange object" {{\n    reward = 10 * reach(color=orange) - 1\n    policy = {policy}\n}}\n'


RULES: dict[str, Rule] = {rule.code: rule for rule in (
    Rule(
        code="E001", name="syntax-error",
        summary="the text does not follow the grammar",
        why="A file that does not parse has no syntax tree, so nothing else in it is checked and `kprc run` "
            "cannot start. Most slips are operators spelled as in another language (`&&`, `=>`, `and`), or an "
            "unclosed brace, parenthesis or string.",
        fix="Write what the grammar expects at the position shown: the formula operators are `!`, `&`, `|`, "
            "`->` and `<->`; each `{`, `(`, `[` and `\"` is closed; string escapes are Python's.",
        example=_HEAD + "rules high { r1: TM => T1 }\n",
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="E002", name="unreadable-file",
        summary="the file cannot be read: missing, not UTF-8, or too large",
        why="kprc checks only what it can read in full: a regular file (or a symlink to one) of UTF-8 text, at "
            "most 16 MiB. A FIFO, a device or a directory is refused before it is opened, so that a check can "
            "neither block nor read without end; a file that is not UTF-8 is reported at its first bad byte.",
        fix="Check the path and the file's permissions, save the file as UTF-8, or split a file over 16 MiB.",
    ),
    Rule(
        code="E003", name="missing-env",
        summary="no `env` declaration",
        why="Every event in a reward, every setting and every policy source is checked against the vocabulary "
            "of the environment, and `kprc run` builds the environment from it: without `env`, neither can "
            "happen.",
        fix="Start the file with `env NAME`: a built-in environment, one an installed package provides, or one "
            "declared in the file with `event` lines or `actions`.",
        example=_MAIN,
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="E004", name="missing-main",
        summary="no `main` task",
        why="KPR recycles auxiliary policies to solve one main task: the formulas relate the auxiliary tasks to "
            "it, and the study attacks its policy. A file without it has nothing to recycle for.",
        fix="Declare the main task with `main NAME \"description\" { ... }`, with a reward to train it from or "
            "a policy source.",
        example=_ENV + _T1,
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="E005", name="formulas-too-large",
        summary="the formulas hold more than 500,000 tasks and operators in all",
        why="Each task or operator of a formula costs about 1.6 KB once lowered to its graph; past 500,000 in "
            "all, a file would take gigabytes, so the parse stops at the first node past the limit. A file "
            "gets there only when generated, e.g. one formula chaining 500,001 tasks with `&`.",
        fix="A KPR formula relates a few tasks to the main one: generate smaller formulas, or split the "
            "knowledge into several files.",
    ),
    Rule(
        code="E006", name="too-many-declarations",
        summary="the file holds more than 30,000 declarations (tasks, rule sets, env, experiment)",
        why="Each declaration (a task, a rule set, the env, the experiment) costs about 8 KB once parsed and "
            "checked; past 30,000 a file would take gigabytes, so the parse stops at the first declaration "
            "past the limit. A file gets there only when generated, e.g. 30,001 `task` lines.",
        fix="A KPR study relates tens of tasks: generate fewer, or split the knowledge into several files.",
    ),
    Rule(
        code="E101", name="duplicate-name",
        summary="a name is declared twice in the same scope",
        why="A name stands for one thing: a formula naming a task declared twice, a rule set listed twice or a "
            "setting given twice would mean whichever came last, silently.",
        fix="Rename one of the two, or remove the repetition.",
        example=_HEAD + 'task T1 "avoid the O" { reward = -10 * reach(letter=O) - 1 }\n' + _R1,
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="E102", name="undefined-task",
        summary="a formula names a task that is not declared",
        why="A formula's tasks become the leaves of its graph, each carrying that task's policy: a task that is "
            "not declared has no policy to carry. It is most often a typo.",
        fix="Declare the task, or correct its name (the hint lists the declared tasks).",
        example=_HEAD + "rules high { r1: TM -> T1 & T2 }\n",
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="E103", name="undefined-rule",
        summary="a rule set or formula reference names nothing",
        why="A knowledge level (`rules low = high[r1]`, `sample(high, ...)`, `levels = [...]`) is built from a "
            "rule set declared before it and from its formulas: a name that matches none leaves the level "
            "undefined.",
        fix="Name a rule set declared above the line, and formulas it holds.",
        example=_HEAD + _R1 + "rules low = hihg[r1]\n",
        fixed=_HEAD + _R1 + "rules low = high[r1]\n",
    ),
    Rule(
        code="E104", name="unknown-env",
        summary="the environment has no vocabulary",
        why="The environment's vocabulary (its events, settings, actions, learners) is what the rest of the "
            "file is checked against and what `kprc run` builds. An environment is built in, provided by an "
            "installed package through the `kprlang.environments` entry point, or declared in the file.",
        fix="Correct the name (the hint lists the known environments), install the package that provides it, "
            "or declare it in the `env` block with `actions` and `event` lines.",
        example="env gridworld\n" + _MAIN,
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="E105", name="unknown-event",
        summary="a reward uses an event the environment does not emit",
        why="A reward is a sum of the environment's per-step events: an event it does not emit would be zero at "
            "every step, and the policy trained from it would learn nothing.",
        fix="Use an event of the environment (the hint lists them), or declare it in the `env` block of an "
            "environment the file declares.",
        example=_ENV + 'main TM "touch the orange object" { reward = 10 * touch(color=orange) - 1 }\n',
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="E106", name="bad-event-argument",
        summary="an event argument is unknown, repeated or ill-typed",
        why="An event's arguments select which occurrences count (`reach(color=orange)`): an unknown, "
            "repeated or ill-typed one would select nothing, or something else than meant.",
        fix="Use the arguments the event declares, each once, with values of their type.",
        example=_ENV + 'main TM "find the orange object" { reward = 10 * reach(colour=orange) - 1 }\n',
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="E107", name="bad-setting",
        summary="a setting is unknown or its value has the wrong type or range",
        why="Settings configure the environment, the training and the experiment: an unknown key is most often "
            "a typo that would leave the default in force, and a value out of range or of the wrong type "
            "would fail, or mislead, only once the run has started.",
        fix="Use a setting the block knows (the hint suggests the nearest), with a value of its type and range.",
        example="env goalgrid { size = 7, max_steps = 0 }\n" + _MAIN,
        fixed="env goalgrid { size = 7, max_steps = 30 }\n" + _MAIN,
    ),
    Rule(
        code="E108", name="bad-policy-source",
        summary="a policy source is unknown or malformed",
        why="A task's policy comes from `train(...)`, `checkpoint(...)`, `rule(...)` or `module(...)`: any "
            "other call, or one with malformed arguments, gives `kprc run` no policy to build.",
        fix="Use one of the four policy sources with its arguments (`train(dqn)`, `checkpoint(\"path\")`, "
            "`rule(\"package.module:function\")`, `module(\"package.module:factory\")`).",
        example=_ENV + _main_with("trian(dqn)"),
        fixed=_ENV + _main_with("train(dqn)"),
    ),
    Rule(
        code="E109", name="missing-checkpoint",
        summary="a checkpoint file does not exist",
        why="A recycled policy is loaded from its checkpoint when the run starts: a missing file would stop the "
            "study after it had trained everything else. Paths are relative to the .kpr file.",
        fix="Correct the path (relative to the .kpr file), or give the task a reward to train it from.",
        example=_HEAD + 'task T2 "avoid the O" { policy = checkpoint("policies/missing.pt") }\n'
                        "rules high { r1: TM -> T1 & T2 }\n",
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="E110", name="untrainable-task",
        summary="a task must be trained but declares no reward",
        why="`train(...)`, and a task without a policy source (which is trained), learn from the task's "
            "reward: without one there is nothing to learn from.",
        fix="Give the task a `reward = ...`, or a policy that is not trained (`checkpoint`, `rule`, `module`).",
        example=_HEAD + 'task T2 "avoid the O" { policy = train(dqn) }\n' + "rules high { r1: TM -> T1 & T2 }\n",
        fixed=_HEAD + 'task T2 "avoid the O" {\n    reward = -10 * reach(letter=O) - 1\n    policy = train(dqn)\n}\n'
                      "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="E111", name="contradicts-main",
        summary="a formula cannot hold while the main task holds",
        why="KPR uses the formulas as knowledge that holds while the main task is being solved: one that is "
            "false whenever the main task holds (or always) contradicts the knowledge it is meant to give. It "
            "is most often a misplaced `!`.",
        fix="Check the negations: the formula must be satisfiable with the main task true.",
        example=_HEAD + "rules high { r1: TM -> T1 & !T1 }\n",
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="E112", name="repeated-declaration",
        summary="a second `env`, `main` or `experiment` declaration",
        why="A file describes one study: one environment, one main task, one experiment. A second one would "
            "silently replace the first.",
        fix="Keep one: merge the two declarations, or move the second study into a file of its own.",
        example=_HEAD + 'main TM2 "find the star" { reward = 10 * reach(shape=star) - 1 }\n' + _R1,
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="E113", name="attack-needs-gradients",
        summary="a gradient attack targets a rule-based main policy",
        why="FGSM, PGD and the other gradient attacks differentiate the victim's policy with respect to its "
            "observation; a hand-written rule has no gradient, so the attack could not be computed.",
        fix="Use a gradient-free attack (`attacks = [square]`), or give the main task a trained policy.",
        example=_ENV + _main_with('rule("mypkg.rules:go_orange")') + _T1 + _R1 + "experiment { attacks = [fgsm] }\n",
        fixed=_ENV + _main_with('rule("mypkg.rules:go_orange")') + _T1 + _R1 + "experiment { attacks = [square] }\n",
    ),
    Rule(
        code="E114", name="no-gradient-path",
        summary="under target = self a gradient attack meets a method that reads only rules",
        why="Under `target = self` each method is attacked through its own path. MLP fusion, and KPR without "
            "its state node, read the observation only through the auxiliary policies: when those are all "
            "rules (constant to a gradient), a gradient attack has no path to follow.",
        fix="Train one of the rule set's tasks, drop `self` from `targets`, or use `attacks = [square]`.",
        example=_ENV + _MAIN + 'task T1 "find the star" { policy = rule("mypkg.rules:go_star") }\n' + _R1
                + "experiment { attacks = [pgd], targets = [main, self] }\n",
        fixed=_ENV + _MAIN + 'task T1 "find the star" { policy = rule("mypkg.rules:go_star") }\n' + _R1
              + "experiment { attacks = [pgd], targets = [main] }\n",
    ),
    Rule(
        code="E115", name="learner-not-available",
        summary="a learner that is not implemented for the environment",
        why="A learner runs only on the environments it has a trainer for (DQN on the gridworld and the Food "
            "Court, PPO on the Atari games): any other would fail when training starts.",
        fix="Use a learner the environment supports (the hint lists them), or leave its name out (`train()`) "
            "for the environment's default.",
        example=_ENV + _main_with("train(ppo)"),
        fixed=_ENV + _main_with("train(dqn)"),
    ),
    Rule(
        code="E116", name="wrong-environment-id",
        summary="the gymnasium id is not the one the environment runs",
        why="The gymnasium id in the file is the environment that runs, never a comment: an id that is not the "
            "one the built-in environment runs would make the file describe a study it does not run.",
        fix="Write the id the environment runs (the hint gives it), or leave the id out.",
        example='env goalgrid "my/GoalGrid-v1"\n' + _MAIN,
        fixed='env goalgrid "kpr/GoalGrid-v0"\n' + _MAIN,
    ),
    Rule(
        code="E117", name="bad-sample",
        summary="a sampled rule set is malformed or cannot be drawn as asked",
        why="`sample(base, formulas = n, tasks = k, draws = d, seed = s)` draws knowledge levels at random from "
            "a rule set's formulas: arguments that are malformed, or that ask for more distinct draws than the "
            "rule set has subsets, cannot be honoured.",
        fix="Ask for what the rule set can give: fewer formulas or draws, or a `tasks` count some subset meets.",
        example=_HEAD + _T2 + "rules high { r1: TM -> T1  r2: TM -> T2 }\n"
                + "rules low = sample(high, formulas = 1, draws = 3)\n",
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1  r2: TM -> T2 }\n"
              + "rules low = sample(high, formulas = 1, draws = 2)\n",
    ),
    Rule(
        code="E118", name="no-expert",
        summary="`init = bc` clones a scripted expert the environment does not have",
        why="`init = bc` starts training by cloning the environment's scripted expert (the Food Court has one): "
            "in an environment without one there is nothing to clone.",
        fix="Drop `init = bc` (and `demos`), or use an environment with a scripted expert.",
        example=_ENV + _main_with("train(dqn, init = bc)"),
        fixed=_ENV + _main_with("train(dqn)"),
    ),
    Rule(
        code="E119", name="unknown-architecture",
        summary="`checkpoint(..., arch = NAME)` names no network architecture",
        why="A checkpoint holding only weights (a CleanRL state dict) is loaded into the network `arch` names: "
            "a name that matches no architecture leaves nothing to load the weights into.",
        fix="Name a known architecture (the hint suggests the nearest): `mlp`, `nature_cnn`, ...",
        example=_HEAD + 'task T2 "avoid the O" { policy = checkpoint("policies/agent.cleanrl_model", '
                        "arch = nature_cn) }\n" + "rules high { r1: TM -> T1 & T2 }\n",
        fixed=_HEAD + 'task T2 "avoid the O" { policy = checkpoint("policies/agent.cleanrl_model", '
                      "arch = nature_cnn) }\n" + "rules high { r1: TM -> T1 & T2 }\n",
        files=("policies/agent.cleanrl_model",),
    ),
    Rule(
        code="E120", name="architecture-of-zip",
        summary="`arch` given for a Stable-Baselines3 .zip, which carries its own architecture",
        why="A Stable-Baselines3 `.zip` records the network it was trained with; an `arch` beside it would be "
            "ignored or contradict it.",
        fix="Drop `arch` from the checkpoint of a `.zip`.",
        example=_HEAD + 'task T2 "avoid the O" { policy = checkpoint("policies/dqn.zip", arch = mlp) }\n'
                + "rules high { r1: TM -> T1 & T2 }\n",
        fixed=_HEAD + 'task T2 "avoid the O" { policy = checkpoint("policies/dqn.zip") }\n'
              + "rules high { r1: TM -> T1 & T2 }\n",
        files=("policies/dqn.zip",),
    ),
    Rule(
        code="E121", name="bad-env-declaration",
        summary="an environment's declaration (an `env` block's, or a package's `kprlang.environments` entry "
                "point) is malformed",
        why="An `env` block with `actions` or `event` lines declares the environment's vocabulary, which `kprc "
            "run` builds the environment from: it needs a way to make the environment (a gymnasium id or an "
            "`entry`), its actions, and well-formed events.",
        fix="Give the gymnasium id (`env mygame \"MyGame-v0\"`) or `entry = \"module:Class\"` (not both), a "
            "positive count or a list of distinct action names, and events whose arguments list values or "
            "name a type (`int`, `str`).",
        example="env mygame {\n    actions = [left, right]\n    event coin\n}\n"
                'main TM "collect coins" { reward = 10 * coin - 1 }\n',
        fixed='env mygame "MyGame-v0" {\n    actions = [left, right]\n    event coin\n}\n'
              'main TM "collect coins" { reward = 10 * coin - 1 }\n',
    ),
    Rule(
        code="E122", name="duplicate-event",
        summary="an `env` block declares an event, or an argument of one, twice",
        why="An event, and each argument of one, is declared once: two declarations of it would disagree on "
            "what it takes, and one of them would silently win.",
        fix="Merge the two declarations into one.",
        example='env mygame "MyGame-v0" {\n    actions = 2\n    event coin(color = [gold, silver])\n    event coin\n}\n'
                'main TM "collect gold" { reward = 10 * coin(color=gold) - 1 }\n',
        fixed='env mygame "MyGame-v0" {\n    actions = 2\n    event coin(color = [gold, silver])\n}\n'
              'main TM "collect gold" { reward = 10 * coin(color=gold) - 1 }\n',
    ),
    Rule(
        code="E123", name="contradictory-rule-set",
        summary="the formulas of a rule set cannot all hold while the main task holds",
        why="KPR reads the formulas of a rule set together: each says what the auxiliary tasks do when the "
            "main task holds. Formulas that each can hold but not all at once say the main task never holds, "
            "so the knowledge is inconsistent and the fused policy follows no formula's intent. The checker "
            "names a smallest set of formulas that conflict: leave any one of them out and the rest agree.",
        fix="Read the named formulas together and drop or weaken one of them; a negation in one of them is "
            "often the slip.",
        example=_HEAD + _T2 + "rules high {\n    r1: TM -> T1\n    r2: TM -> !T1 & T2\n}\n",
        fixed=_HEAD + _T2 + "rules high {\n    r1: TM -> T1\n    r2: TM -> T2\n}\n",
    ),
    Rule(
        code="W201", name="formula-without-main",
        summary="a formula does not mention the main task",
        why="KPR reads a formula as knowledge about solving the main task (`TM -> ...`): one that leaves the "
            "main task out relates auxiliary tasks only, and tells the fused policy nothing about the task it "
            "is solving.",
        fix="Relate the formula to the main task, as in `TM -> T1 & !T2`.",
        example=_HEAD + _T2 + "rules high {\n    r1: TM -> T1\n    r2: T1 -> T2\n}\n",
        fixed=_HEAD + _T2 + "rules high {\n    r1: TM -> T1\n    r2: TM -> T2\n}\n",
    ),
    Rule(
        code="W202", name="tautology",
        summary="a formula holds whatever the tasks do",
        why="A formula that holds whatever the tasks do carries no knowledge, yet it costs a graph and a vote "
            "in the fused policy.",
        fix="Remove it, or write the relation that was meant.",
        example=_HEAD + "rules high {\n    r1: TM -> T1\n    r2: TM -> T1 | !T1\n}\n",
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="W203", name="duplicate-formula",
        summary="a formula is equivalent to another in its rule set",
        why="Two equivalent formulas say the same thing twice: the fused policy counts that knowledge twice.",
        fix="Remove one of them.",
        example=_HEAD + "rules high {\n    r1: TM -> T1\n    r2: !T1 -> !TM\n}\n",
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="W204", name="subsumed-formula",
        summary="a formula is implied by another in its rule set",
        why="A formula implied by another of its rule set adds no knowledge that the set does not hold already; "
            "it weighs that part twice. Checked while the rule set is small enough to tabulate: (n² + s) · "
            "2^k ≤ 2^30 for n formulas of s nodes in all over k tasks.",
        fix="Remove the weaker formula, or silence the rule where a level holds both on purpose "
            "(`# kprc: allow W204`, as in knowledge/foodcourt.kpr).",
        example=_HEAD + _T2 + "rules high {\n    r1: TM -> T1 & T2\n    r2: TM -> T1\n}\n",
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="W205", name="unused-task",
        summary="an auxiliary task is used by no formula",
        why="KPR reads auxiliary policies only through the formulas: a task that no formula names is trained "
            "or loaded for nothing.",
        fix="Relate the task to the main one in a formula, or remove it.",
        example=_HEAD + _T2 + _R1,
        fixed=_HEAD + _T2 + "rules high { r1: TM -> T1 & T2 }\n",
    ),
    Rule(
        code="W206", name="event-never-fires",
        summary="an event argument names a value the environment never produces",
        why="An event argument naming a value the environment never produces (a colour no object has) makes "
            "the event never fire: that part of the reward is always zero.",
        fix="Use a value the environment produces (the hint lists them).",
        example=_ENV + 'main TM "find the pink object" { reward = 10 * reach(color=pink) - 1 }\n',
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="W207", name="constant-reward",
        summary="a reward has no event: every policy is equally good",
        why="A reward without an event pays every policy the same: training from it learns nothing.",
        fix="Add the events that tell good behaviour from bad, as in `10 * reach(color=orange) - 1`.",
        example=_ENV + 'main TM "find the orange object" { reward = -1 }\n',
        fixed=_ENV + _MAIN,
    ),
    Rule(
        code="W208", name="empty-rule-set",
        summary="a rule set holds no formula",
        why="A knowledge level without a formula gives KPR nothing to fuse: its row of the study measures "
            "nothing.",
        fix="List at least one formula in it, or remove it.",
        example=_HEAD + _R1 + "rules none = high[]\n",
        fixed=_HEAD + _R1 + "rules low = high[r1]\n",
    ),
    Rule(
        code="W209", name="unused-noqa",
        summary="a noqa comment silences nothing",
        why="A `# noqa` that silences nothing is left over from a warning that is gone, or names the wrong "
            "code; either way it would hide a warning that appears there later.",
        fix="Remove the comment, or the codes in it that silence nothing.",
        example=_HEAD + "rules high { r1: TM -> T1 }  # noqa: W204\n",
        fixed=_HEAD + _R1,
    ),
    # A finished run's codes (`kprlang.formulas`): no file alone triggers them, so no example; their golden
    # cases pair a file with a run directory's results.json (tests/golden/W30x.kpr, W30x.run/).
    # Reported from a finished run (`kprlang.formulas`, ``kprc check --run DIR``), not from the text alone
    Rule(
        code="W210", name="forced-task",
        summary="the formulas of a rule set fix a task's value wherever they hold",
        why="A formula's leaf carries the auxiliary task's policy into the fused decision. Where the rule set's "
            "formulas, read together, leave a task only one value (say `TM -> T1` with `!TM -> T1`), the "
            "knowledge does not relate that task to the main task at all: it says the task always holds, or "
            "never, which is seldom what was meant.",
        fix="Read the formulas that mention the task together (the labels point at them); usually one of "
            "them has a negation too many or names the wrong task.",
        example=_HEAD + "rules high {\n    r1: TM -> T1\n    r2: !TM -> T1\n}\n",
        fixed=_HEAD + _R1,
    ),
    Rule(
        code="W211", name="irrelevant-task",
        summary="a task some formula mentions makes no difference to its rule set",
        why="Read together, the formulas of a rule set may cancel a task out: `TM -> T1 | T2` with "
            "`TM -> T1 | !T2` say `TM -> T1`, whatever T2 does. The task's policy then sits in the graphs "
            "without the knowledge saying anything about it, and each formula alone looks fine.",
        fix="Drop the task from the formulas that mention it (the labels point at them), or write what "
            "was meant about it.",
        example=_HEAD + _T2 + "rules high {\n    r1: TM -> T1 | T2\n    r2: TM -> T1 | !T2\n}\n",
        fixed=_HEAD + _T2 + "rules high {\n    r1: TM -> T1 | T2\n    r2: TM -> !T2\n}\n",
    ),
    Rule(
        code="W301", name="formula-disagrees-with-main",
        summary="in a run, the formula's policy mostly disagrees with the main policy on held-out states",
        why="KPR fits each formula's graph policy to take the main policy's action (eq. 7). A formula whose "
            "policy does so on fewer than half of the held-out states (the fusion data's episodes it was "
            "not fitted on) names tasks whose policies do not tell what the main task does: it adds a "
            "confident wrong voter, or a fit that only memorised its training states.",
        fix="Check that the formula holds whenever the main task does (its auxiliary tasks are true on the "
            "way to the main goal), and that those tasks' policies were trained well (the report's training "
            "table); otherwise leave the formula out of the level. The report's \"Your formulas\" table gives "
            "its train and held-out agreement: a large gap is overfitting (more fusion episodes help).",
    ),
    Rule(
        code="W302", name="formula-never-kept",
        summary="in a run, the vote almost never keeps the formula's policy",
        why="The vote (eq. 8) keeps only the most confident formula policies (the 3 of lowest entropy). One "
            "that is kept on under 2% of the held-out states, clean and under every attack, changes almost "
            "no decision: it costs fitting and evaluation time and makes the rule set look larger than the "
            "knowledge that acts.",
        fix="Leave the formula out, or make it more specific (a conjunction of the tasks it names is more "
            "decisive than a disjunction). Silence it with `# noqa: W302` on the formula's line when you "
            "keep it on purpose.",
    ),
    Rule(
        code="W303", name="formula-hurts-under-attack",
        summary="in a run, leaving the formula out of the vote raises its agreement under attack",
        why="Under attack the vote should hold the main policy's clean action. When leaving one formula out "
            "of the vote raises the vote's agreement with that action on the attacked held-out states by "
            "more than 2 points and two standard errors, that formula's policy is moved by the attack (its "
            "auxiliary policies are fooled with the main one) and pulls the vote with it. The figure is at "
            "the level of states, with the network as fitted (not refitted without the formula).",
        fix="Run the level without the formula and compare the attacked returns in the report; prefer "
            "formulas over tasks whose policies differ from the main policy's (other features, other "
            "networks), which a perturbation crafted against the main policy moves less.",
    ),
)}
"""Every diagnostic code, in the order `kprc rules` lists them: what it checks, why, how to fix it, an example."""
