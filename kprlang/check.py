"""Semantic analysis: one pass over a parsed file that collects every diagnostic and, when there is no
error, builds the `kprlang.ir.Program`.

What is checked (codes in `kprlang.rules.RULES`): declarations present and unique; environment,
its settings and the events rewards use, against `kprlang.registry` (no environment is imported); policy
sources (a `rule(...)` or `module(...)` is never imported, a checkpoint never loaded: only its path is
looked at, and its `arch` against `registry.NETWORK_ARCHS`); formulas: names resolve, and each rule
set's truth tables (`kprlang.lints.rule_set_logic`); then the lints of `kprlang.lints` read what this
pass resolved.
"""

from __future__ import annotations

import difflib
import functools
import itertools
import re
from pathlib import Path
from typing import Collection, Iterable

from kprlang import ast, ir, lints, registry, vocab
from kprlang.ast import Span
from kprlang.diagnostics import Diagnostic, Label
from kprlang.levels import SampleError, draw_subsets
from kprlang.lower import to_text, walk

_RULE_REF = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")


SUGGESTION_BUDGET = 50_000
"""The `did you mean` comparisons (difflib, one per candidate name) one file may make among its own
names (tasks, rule sets, formulas); past it a hint lists the names instead of guessing. 20,000
undefined tasks among 20,000 declared ones made 4 * 10^8 comparisons."""

_SMALL = 64
"""Choice sets up to this size (a vocabulary's events, a learner's options) are not budgeted."""


_GUESSED_CHARS = 64
"""Names longer than this are never compared (difflib's ratio is quadratic in the length) and are
shown cut in a listing."""


def _did_you_mean(word: str, choices: Iterable[str], what: str) -> str:
    choices = tuple(choices)
    if len(choices) <= _SMALL:  # a vocabulary's names: the same few questions again and again
        return _did_you_mean_among_few(word, choices, what)
    return _guess(word, choices, what)


@functools.lru_cache(maxsize=1024)
def _did_you_mean_among_few(word: str, choices: tuple[str, ...], what: str) -> str:
    return _guess(word, choices, what)


def _guess(word: str, choices: tuple[str, ...], what: str) -> str:
    close = _closest(word, choices)
    return f"did you mean '{close}'?" if close is not None else _listing(choices, what)


def _closest(word: str, choices: Iterable[str]) -> str | None:
    """The choice ``word`` most likely meant: the same letters in another case (names are case-sensitive),
    else the closest spelling (`difflib`, ratio at least 0.6, case ignored); None if none is close."""
    if len(word) > _GUESSED_CHARS:
        return None
    by_lower = {c.lower(): c for c in choices if len(c) <= _GUESSED_CHARS}
    if word.lower() in by_lower:
        return by_lower[word.lower()]
    close = difflib.get_close_matches(word.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[close[0]] if close else None


def _value_hint(value: ir.Scalar, key: str, values: Iterable[object]) -> str:
    """An event argument's hint: the name meant, if one is close (a number is never guessed), and the
    values it takes."""
    values = tuple(map(str, values))
    listing = f"{key} is one of {', '.join(values)}"
    close = _closest(value, values) if isinstance(value, str) else None
    return f"did you mean '{close}'? {listing}" if close is not None else listing


def _listing(choices: Collection[str], what: str) -> str:
    """The first 12 ``choices``; ``what`` names them."""
    shown = ", ".join(c if len(c) <= _GUESSED_CHARS else c[:_GUESSED_CHARS] + "..."
                      for c in itertools.islice(choices, 12))
    shown += ", ..." if len(choices) > 12 else ""
    return f"{what}: {shown}" if choices else f"no {what} are declared"


class _Checker:
    def __init__(self, file: ast.File):
        self.file = file
        self.path = Path(file.path)
        self.diags: list[Diagnostic] = []
        self.vocab: vocab.EnvVocab | None = None
        self.task_name_spans: dict[str, Span] = {}
        self.mentioned: set[str] = set()
        """Every task name any formula mentions (W205), including formulas with errors."""
        self.formula_names: dict[str, Iterable[str]] = {}
        """Every formula name a rule set declares, including those with errors (for subsets)."""
        self.logic: list[lints.RuleSetLogic] = []
        """Each rule set's formulas with their truth tables and verdicts, for the lints."""
        self.logic_left = [lints.FILE_BUDGET]
        """What the per-formula truth tables may still spend (bit operations; `lints.rule_set_logic`)."""
        self.suggest_left = SUGGESTION_BUDGET
        self.runnable = registry.runnable_envs()
        self.suggested: dict[tuple[str, str, int], str] = {}
        self.by_name: dict[str, dict[str, ir.Formula]] = {}
        """A rule set's formulas by name, built once (subsets of it look them up)."""
        self.flawed_rule_sets: set[str] = set()
        """Rule sets declared with an error (reported at it): a sample or subset that could not be made,
        or one missing a formula that has an error. Still declared for the rest of the check, so a
        `levels` entry or a subset naming one gets no "no rule set" of its own, and a sample of one is
        not measured (its count of formulas would be wrong)."""
        self.broken_events: set[str] = set()
        """Events a declared env declares with an error: their uses are not reported as unknown."""

    # ---- reporting ---------------------------------------------------------------------------

    def report(self, code: str, message: str, span: Span, hint: str | None = None,
               labels: tuple[Label, ...] = ()) -> None:
        self.diags.append(Diagnostic(code=code, message=message, span=span, hint=hint, labels=labels))

    @property
    def has_errors(self) -> bool:
        return any(d.severity == "error" for d in self.diags)

    def _file_span(self) -> Span:
        return Span(file=self.file.path, line=1, col=1, end_line=1, end_col=1)

    def suggest(self, word: str, choices: Collection[str], what: str) -> str:
        """`_did_you_mean` among the file's own names, within `SUGGESTION_BUDGET` (the same word among
        the same names asked again costs nothing)."""
        n = len(choices)
        if n <= _SMALL:
            return _did_you_mean(word, choices, what)
        key = (word, what, n)
        if key not in self.suggested:
            if n <= self.suggest_left:
                self.suggest_left -= n
                self.suggested[key] = _did_you_mean(word, choices, what)
            else:
                self.suggested[key] = _listing(choices, what)
        return self.suggested[key]

    # ---- the pass ----------------------------------------------------------------------------

    def run(self) -> ir.Program | None:
        decls = self.file.decls
        envs = [d for d in decls if isinstance(d, ast.EnvDecl)]
        mains = [d for d in decls if isinstance(d, ast.TaskDecl) and d.is_main]
        experiments = [d for d in decls if isinstance(d, ast.ExperimentDecl)]
        for kind, found in (("env", envs), ("main", mains), ("experiment", experiments)):
            for extra in found[1:]:
                self.report("E112", f"a second `{kind}` declaration", extra.span,
                            f"the first is on line {found[0].span.line}; a file describes one {kind}")
        if not envs:
            self.report("E003", "no `env` declaration", self._file_span(),
                        'start the file with e.g. `env goalgrid "kpr/GoalGrid-v0"`; known environments: '
                        + ", ".join(registry.ENVIRONMENTS))
        if not mains:
            self.report("E004", "no `main` task", self._file_span(),
                        'declare it with `main TM "description" { reward = ... }`')

        env = self._env(envs[0]) if envs else None
        tasks = self._tasks([d for d in decls if isinstance(d, ast.TaskDecl)], mains[0] if mains else None)
        main_name = mains[0].name.value if mains else None
        rule_sets = self._rule_sets(decls, tasks, main_name)
        facts = lints.Facts(main=main_name, rule_sets=tuple(self.logic), mentioned=frozenset(self.mentioned),
                            tasks=tuple((name, self.task_name_spans[name]) for name in tasks))
        for lint in lints.LINTS.values():
            lint(facts, self.report)
        experiment = self._experiment(experiments[0] if experiments else None, rule_sets, tasks, main_name)

        if self.has_errors or env is None or main_name is None or experiment is None:
            return None
        return ir.Program(
            path=self.path,
            env=env,
            main=tasks[main_name],
            tasks={n: t for n, t in tasks.items() if n != main_name},
            rule_sets=rule_sets,
            experiment=experiment,
        )

    # ---- env ---------------------------------------------------------------------------------

    def _env(self, decl: ast.EnvDecl) -> ir.EnvSpec | None:
        """A built-in environment, one the file declares (`_declared_env`), or one an installed package
        gives through its `kprlang.environments` entry point (E121 when that fails)."""
        if _declares(decl):
            return self._declared_env(decl)
        name = decl.name.value
        v = registry.ENVIRONMENTS.get(name)
        source = "builtin"
        if v is None:
            try:
                v = registry.entry_point_vocab(name)
            except registry.EntryPointError as e:
                self.report("E121", str(e), decl.name.span,
                            f"a {registry.ENTRY_POINT_GROUP} entry point gives a kprlang.vocab.EnvVocab named "
                            "after it (or a function of no argument returning one)")
                return None
            if v is None:
                self.report("E104", f"unknown environment '{name}'", decl.name.span,
                            _did_you_mean(name, (*registry.ENVIRONMENTS, *registry.entry_point_names()),
                                          "known environments")
                            + f"; or declare your own: env {name} {{ actions = [...]  event NAME \"...\" }},"
                              f" or install a package with a {registry.ENTRY_POINT_GROUP} entry point")
                return None
            source = "package"
        self.vocab = v
        gym_id = v.gym_id
        if decl.gym_id is not None:
            gym_id = str(decl.gym_id.value)
            if not gym_id.strip():
                self.report("E107", "the environment id is empty", decl.gym_id.span, f'the default is "{v.gym_id}"')
            elif not v.gym_id:
                self.report("E116", f"env {v.name} is made by {v.entry}, not from a gymnasium id", decl.gym_id.span,
                            "leave the id out")
            elif gym_id != v.gym_id:  # the id that runs is the vocabulary's: a different one would be decorative
                self.report("E116", f"env {v.name} runs \"{v.gym_id}\", not \"{gym_id}\"", decl.gym_id.span,
                            f'write "{v.gym_id}" or leave the id out')
        params = self._settings(decl.settings, v.params, f"a setting of env {v.name}")
        return ir.EnvSpec(
            name=v.name, gym_id=gym_id, params=params, n_actions=v.n_actions,
            action_meanings=v.action_meanings, default_learner=v.default_learner, span=decl.span,
            source=source, vocab=None if source == "builtin" else v,
        )

    # ---- an environment the file declares ------------------------------------------------------

    def _declared_env(self, decl: ast.EnvDecl) -> ir.EnvSpec | None:
        """The vocabulary an `env` block declares (`DECLARATION_SETTINGS`, ``actions``, `event` lines; any
        other setting a constructor argument), checked: E121 for a malformed part, E122 for an event or
        event argument declared twice, E101 for a setting given twice. The rewards are then checked
        against it as against a built-in vocabulary."""
        name = decl.name.value
        reported = len(self.diags)
        if name in registry.ENVIRONMENTS:
            self.report("E121", f"env {name} is built in: its vocabulary cannot be declared again", decl.name.span,
                        "give your environment another name, or drop its `event` lines and `actions`")
            return None
        given: dict[str, ast.Setting] = {}
        for s in decl.settings:
            key = s.key.value
            if key in given:
                self.report("E101", f"'{key}' is set twice", s.key.span, f"first set on line {given[key].span.line}")
            else:
                given[key] = s
        meta = self._settings([s for k, s in given.items() if k in _DECLARATION_NAMES], DECLARATION_SETTINGS,
                              f"a setting of env {name}")
        actions = self._declared_actions(decl, given.get("actions"))
        entry = meta.get("entry")
        gym_id = str(decl.gym_id.value) if decl.gym_id is not None else ""
        if entry is not None and not _RULE_REF.match(entry):
            self.report("E121", f"'{entry}' is not a module:Class reference", given["entry"].value.span,
                        'write "package.module:Class" (the module is found next to the .kpr file, or installed)')
        if decl.gym_id is not None and not gym_id.strip():
            self.report("E121", "the environment id is empty", decl.gym_id.span,
                        'write its gymnasium id, as in "CartPole-v1", or give `entry = "module:Class"`')
        elif entry is None and not gym_id:
            self.report("E121", f"env {name} says neither its gymnasium id nor its class", decl.name.span,
                        f'write `env {name} "Its-Id-v0" {{ ... }}` or set `entry = "module:Class"`')
        elif entry is not None and gym_id:
            self.report("E121", f"env {name} gives both a gymnasium id and an entry", decl.gym_id.span,
                        "keep one: the id of a registered environment, or the module:Class to instantiate")
        params = tuple(p for p in (self._constructor_param(s) for k, s in given.items()
                                   if k not in _DECLARATION_NAMES and k != "actions") if p is not None)
        events = self._declared_events(decl.events, name)
        if len(self.diags) > reported or actions is None:
            self.vocab = _partial_vocab(name, events, self.broken_events)
            return None
        eps = float(meta["eps"])
        sweep = meta.get("eps_sweep") or tuple(sorted({min(1.0, e) for e in (eps / 2, eps, 2 * eps, 5 * eps)}))
        v = vocab.EnvVocab(
            name=name, gym_id=gym_id, action_meanings=actions, events=events, params=params,
            default_learner=meta["learner"], eps=eps, eps_sweep=tuple(sweep),
            attacks=tuple(meta.get("attacks") or registry.PAPER_ATTACKS), paper_episodes=int(meta["episodes"]),
            doc=f"declared in {self.file.path}", observation=meta["observation"], entry=entry,
        )
        self.vocab = v
        return ir.EnvSpec(
            name=name, gym_id=gym_id, params={p.name: p.default for p in params}, n_actions=v.n_actions,
            action_meanings=actions, default_learner=v.default_learner, span=decl.span, source="file", vocab=v,
        )

    def _declared_actions(self, decl: ast.EnvDecl, s: ast.Setting | None) -> tuple[str, ...] | None:
        """``actions = N`` (named ``ACTION_0`` ...) or ``actions = [left, right]``; None after E121."""
        if s is None:
            self.report("E121", f"env {decl.name.value} declares no actions", decl.name.span,
                        "add `actions = 2` (a count) or `actions = [left, right]` (their meanings, in order)")
            return None
        value = s.value
        if isinstance(value, ast.Value):
            if value.kind != "number" or not float(value.value).is_integer() or not 1 <= value.value <= MAX_ACTIONS:
                self.report("E121", f"'actions' takes a count from 1 to {MAX_ACTIONS} or a list of names, "
                            f"not {value.value!r}", value.span, "as in `actions = 2` or `actions = [left, right]`")
                return None
            return tuple(f"ACTION_{i}" for i in range(int(value.value)))
        names: list[str] = []
        for item in value.items:
            if item.kind != "name":
                self.report("E121", f"an action is named, not {item.value!r}", item.span,
                            "as in `actions = [left, right]`, or a count: `actions = 2`")
                return None
            if item.value in names:
                self.report("E121", f"action '{item.value}' is listed twice", item.span)
                return None
            names.append(str(item.value))
        if not names:
            self.report("E121", "the action list is empty", value.span, "an environment has at least one action")
            return None
        return tuple(names)

    def _constructor_param(self, s: ast.Setting) -> vocab.Param | None:
        """A setting of a declared env that is not part of its vocabulary: an argument of its constructor
        (``gymnasium.make(id, **params)`` or ``Class(**params)``), typed by its value."""
        v = s.value
        if isinstance(v, ast.ListValue):
            self.report("E121", f"constructor argument '{s.key.value}' takes one value, not a list", v.span,
                        "the settings of a declared env other than "
                        + ", ".join(("actions", *(p.name for p in DECLARATION_SETTINGS)))
                        + " are passed to its constructor")
            return None
        if v.kind == "number":
            kind = "int" if isinstance(v.value, int) else "float"
            return vocab.Param(name=s.key.value, type=kind, default=v.value, doc="a constructor argument")
        if v.kind == "name" and v.value in ("true", "false"):
            return vocab.Param(name=s.key.value, type="bool", default=v.value == "true", doc="a constructor argument")
        return vocab.Param(name=s.key.value, type="str", default=str(v.value), doc="a constructor argument")

    def _declared_events(self, decls: tuple[ast.EventDecl, ...], env: str) -> tuple[vocab.EventSig, ...]:
        """The well-formed `event` lines as signatures; the names of the others go to ``broken_events``
        (their uses are then not reported again, as unknown)."""
        out: list[vocab.EventSig] = []
        first: dict[str, ast.EventDecl] = {}
        for d in decls:
            name = d.name.value
            if name in first:
                self.report("E122", f"env {env} declares event '{name}' twice", d.name.span,
                            f"first declared on line {first[name].span.line}")
                continue
            first[name] = d
            reported = len(self.diags)
            kind = "flag"
            if d.kind is not None:
                if d.kind.value not in ("flag", "value"):
                    self.report("E121", f"'{d.kind.value}' is not an event kind", d.kind.span,
                                "`flag` (the default: 1 on the step it happens) or `value` (a magnitude)")
                kind = d.kind.value
            args: list[vocab.EventArg] = []
            seen: dict[str, ast.EventParam] = {}
            for p in d.params:
                pname = p.name.value
                if pname in seen:
                    self.report("E122", f"event '{name}' declares argument '{pname}' twice", p.name.span,
                                f"first declared at column {seen[pname].span.col}")
                    continue
                seen[pname] = p
                arg = self._event_arg(p, name)
                if arg is not None:
                    args.append(arg)
            if len(self.diags) > reported:
                self.broken_events.add(name)
                continue
            out.append(vocab.EventSig(name=name, args=tuple(args), kind=kind, positional=len(args) == 1,
                                      doc=d.doc or ""))
        return tuple(out)

    def _event_arg(self, p: ast.EventParam, event: str) -> vocab.EventArg | None:
        """``name: int`` / ``name: str`` (any value) or ``name = [v, ...]`` (whole numbers or names); None
        after E121."""
        pname = p.name.value
        if p.type is not None:
            if p.type.value not in ("int", "str"):
                self.report("E121", f"'{p.type.value}' is not an event argument type", p.type.span,
                            "`int` or `str`, or list the values it takes: " + f"`{pname} = [a, b]`")
                return None
            return vocab.EventArg(name=pname, values=(), type=p.type.value, any_value=True)
        items = p.values.items if p.values is not None else ()
        if not items:
            self.report("E121", f"argument '{pname}' of event '{event}' lists no values", p.span,
                        f"list them, or write `{pname}: str` (or `int`) for any value")
            return None
        numbers = [i for i in items if i.kind == "number"]
        if numbers and len(numbers) < len(items):
            self.report("E121", f"argument '{pname}' of event '{event}' mixes numbers and names", p.values.span,
                        "an argument takes whole numbers or names, not both")
            return None
        bad = next((i for i in numbers if not float(i.value).is_integer()), None)
        if bad is not None:
            self.report("E121", f"argument '{pname}' of event '{event}' takes whole numbers, not {bad.value}", bad.span)
            return None
        values: list[vocab.Scalar] = [int(i.value) if numbers else str(i.value) for i in items]
        for j, (item, value) in enumerate(zip(items, values)):
            if value in values[:j]:
                self.report("E121", f"argument '{pname}' of event '{event}' lists {value} twice", item.span)
                return None
        return vocab.EventArg(name=pname, values=tuple(values), type="int" if numbers else "str")

    # ---- typed settings (env params, experiment settings, learner options) --------------------

    def _settings(self, settings: Iterable[ast.Setting], params: tuple[vocab.Param, ...], what: str) -> dict:
        out = {p.name: p.default for p in params if p.default is not None}
        seen: dict[str, ast.Setting] = {}
        by_name = {p.name: p for p in params}
        for s in settings:
            key = s.key.value
            if key in seen:
                self.report("E101", f"'{key}' is set twice", s.key.span, f"first set on line {seen[key].span.line}")
                continue
            seen[key] = s
            param = by_name.get(key)
            if param is None:
                self.report("E107", f"'{key}' is not {what}", s.key.span, _did_you_mean(key, by_name, "settings"))
                continue
            value = self._typed(s.value, param, s.key.value)
            if value is not None:
                out[key] = value
        return out

    def _typed(self, node: ast.Value | ast.ListValue, p: vocab.Param, key: str):
        """The checked Python value of ``node`` for ``p``, or None after reporting E107."""
        if p.is_list:
            items = _items(node)
            values = [self._scalar(i, p, key) for i in items]
            if any(v is None for v in values):
                return None
            for j, (item, v) in enumerate(zip(items, values)):
                if v in values[:j]:
                    self.report("E107", f"'{key}' lists {item.value} twice", item.span)
                    return None
            if len(values) < p.min_items:
                self.report("E107", f"'{key}' needs at least {p.min_items} value{'s' if p.min_items > 1 else ''}",
                            node.span, f"choose from {', '.join(map(str, p.values))}, or leave '{key}' out for "
                            "its default" if p.values else f"leave '{key}' out for its default")
                return None
            return tuple(values)
        if isinstance(node, ast.ListValue):
            self.report("E107", f"'{key}' takes one value, not a list", node.span)
            return None
        return self._scalar(node, p, key)

    def _scalar(self, v: ast.Value, p: vocab.Param, key: str):
        def bad(msg: str, hint: str | None = None) -> None:
            self.report("E107", msg, v.span, hint)

        if p.type in ("int", "float"):
            if v.kind != "number":
                return bad(f"'{key}' takes a number, not '{v.value}'")
            if p.type == "int" and not float(v.value).is_integer():
                return bad(f"'{key}' takes a whole number, not {v.value}")
            x = int(v.value) if p.type == "int" else float(v.value)
            if (p.min is not None and x < p.min) or (p.max is not None and x > p.max):
                lo = "-inf" if p.min is None else f"{p.min:g}"
                hi = "inf" if p.max is None else f"{p.max:g}"
                return bad(f"'{key}' = {v.value} is outside [{lo}, {hi}]")
            return x
        if p.type == "bool":
            if v.kind == "name" and v.value in ("true", "false"):
                return v.value == "true"
            return bad(f"'{key}' takes true or false, not '{v.value}'")
        if v.kind == "number":
            return bad(f"'{key}' takes a name, not the number {v.value}")
        if p.type == "choice" and v.value not in p.values:
            hint = p.not_values.get(str(v.value)) or _did_you_mean(str(v.value), map(str, p.values), "valid values")
            return bad(f"'{v.value}' is not a valid {key} value", hint)
        return str(v.value)

    # ---- tasks -------------------------------------------------------------------------------

    def _tasks(self, decls: list[ast.TaskDecl], main: ast.TaskDecl | None) -> dict[str, ir.Task]:
        out: dict[str, ir.Task] = {}
        first: dict[str, ast.TaskDecl] = {}
        for d in decls:
            name = d.name.value
            if d.is_main and d is not main:
                continue  # E112 already
            if name in first:
                self.report("E101", f"task '{name}' is declared twice", d.name.span,
                            f"first declared on line {first[name].span.line}")
                continue
            first[name] = d
            self.task_name_spans[name] = d.name.span
            task = self._task(d)
            if task is not None:
                out[name] = task
        return out

    def _task(self, d: ast.TaskDecl) -> ir.Task | None:
        reward_ast: ast.Reward | None = None
        policy_ast: ast.Call | None = None
        for f in d.fields:
            key = f.key.value
            if (key == "reward" and reward_ast is not None) or (key == "policy" and policy_ast is not None):
                self.report("E101", f"'{key}' is given twice in task '{d.name.value}'", f.key.span)
                continue
            if key == "reward":
                reward_ast = f.value
            else:
                policy_ast = f.value
        reward = self._reward(reward_ast) if reward_ast is not None else None
        ok = reward_ast is None or reward is not None
        if policy_ast is None:
            if reward_ast is None:
                self.report("E110", f"task '{d.name.value}' has neither a reward nor a policy", d.name.span,
                            "give it `reward = ...` to train it, or `policy = checkpoint(\"...\")` / `rule(\"m:f\")`")
                return None
            learner = self.vocab.default_learner if self.vocab else "dqn"
            self._learner_available(learner, d.name.span)
            policy: ir.PolicySource | None = ir.TrainSource(learner=learner)
        else:
            policy = self._policy(policy_ast, d, reward_ast is not None)
        if d.is_main and reward_ast is None:
            self.report("E110", f"the main task '{d.name.value}' declares no reward", d.name.span,
                        "every method is evaluated by the main task's return")
            ok = False
        if policy is None or not ok:
            return None
        return ir.Task(name=d.name.value, description=d.description, reward=reward, policy=policy,
                       is_main=d.is_main, span=d.span)

    def _learner_available(self, learner: str, span: Span) -> None:
        """E115 when the runtime can run this env but not with this learner. (An env no learner is
        implemented for is refused by `kprc run` at its declaration; its files still check.)"""
        if self.vocab is None or self.vocab.name not in self.runnable:
            return
        if self.vocab.name not in registry.LEARNERS[learner].envs:
            ok = [lr.name for lr in registry.LEARNERS.values() if self.vocab.name in lr.envs]
            self.report("E115", f"learner '{learner}' is not implemented for env {self.vocab.name}", span,
                        f"env {self.vocab.name} trains with " + ", ".join(ok))

    def _reward(self, r: ast.Reward) -> ir.Reward | None:
        terms: list[ir.RewardTerm] = []
        ok = True
        for t in r.terms:
            if t.event is None:
                terms.append(ir.RewardTerm(coef=t.coef))
                continue
            event = self._event(t.event)
            if event is None:
                ok = False
            else:
                terms.append(ir.RewardTerm(coef=t.coef, event=event))
        if ok and not any(t.event for t in terms):
            self.report("W207", "this reward has no event: every policy earns the same", r.span,
                        "add an event term such as " + (f"`10 * {self.vocab.events[0].name}(...)`" if self.vocab and self.vocab.events else "one"))
        return ir.Reward(terms=tuple(terms)) if ok else None

    def _event(self, call: ast.Call) -> ir.Event | None:
        if self.vocab is None:
            return None  # E003/E104 already reported; events cannot be checked
        name = call.func.value
        sig = self.vocab.event(name)
        if sig is None and name in self.broken_events:
            return None  # its declaration's error is reported
        if sig is None:
            self.report("E105", f"environment {self.vocab.name} has no event '{name}'", call.func.span,
                        _did_you_mean(name, [e.name for e in self.vocab.events], "its events"))
            return None
        args: dict[str, ir.Scalar] = {}
        ok = True
        for i, a in enumerate(call.args):
            if a.name is None:
                if not (sig.positional and i == 0):
                    names = ", ".join(f"{x.name}=" for x in sig.args) or "no arguments"
                    what, hint = ("named arguments", f"{name} takes {names}") if sig.args else \
                        ("no arguments", f"write `{name}` alone")
                    self.report("E106", f"'{name}' takes {what}", a.span, hint)
                    ok = False
                    continue
                spec, key, key_span = sig.args[0], sig.args[0].name, a.span
            else:
                key, key_span = a.name.value, a.name.span
                spec = sig.arg(key)
                if spec is None:
                    self.report("E106", f"'{name}' has no argument '{key}'", key_span,
                                _did_you_mean(key, [x.name for x in sig.args], f"arguments of {name}"))
                    ok = False
                    continue
            if key in args:
                self.report("E106", f"argument '{key}' of '{name}' is given twice", key_span)
                ok = False
                continue
            v = a.value
            if spec.type == "int":
                if v.kind != "number" or not float(v.value).is_integer():
                    self.report("E106", f"'{key}' of '{name}' takes a whole number, not '{v.value}'", v.span)
                    ok = False
                    continue
                value: ir.Scalar = int(v.value)
            else:
                if v.kind == "number":
                    self.report("E106", f"'{key}' of '{name}' takes a name, not the number {v.value}", v.span,
                                _value_hint(str(v.value), key, spec.values) if spec.values else None)
                    ok = False
                    continue
                value = str(v.value)
            if value not in spec.values and not spec.any_value:
                self.report("W206", f"{name}({key}={value}) can never fire in {self.vocab.name}", v.span,
                            _value_hint(value, key, spec.values))
            args[key] = value
        return ir.Event(name=name, args=args) if ok else None

    def _policy(self, call: ast.Call, task: ast.TaskDecl, has_reward: bool) -> ir.PolicySource | None:
        func = call.func.value
        positional = [a for a in call.args if a.name is None]
        named = [a for a in call.args if a.name is not None]
        if func == "train":
            if len(positional) > 1:
                self.report("E108", "train takes one learner name", positional[1].span, "as in train(dqn, steps=50000)")
                return None
            learner = self.vocab.default_learner if self.vocab else "dqn"
            learner_span = call.span
            if positional:
                v = positional[0].value
                learner, learner_span = str(v.value), v.span
                if v.kind != "name" or learner not in registry.LEARNERS:
                    self.report("E108", f"unknown learner '{learner}'", v.span,
                                _did_you_mean(learner, registry.LEARNERS, "learners"))
                    return None
            self._learner_available(learner, learner_span)
            options = self._settings(
                (ast.Setting(span=a.span, key=a.name, value=a.value) for a in named),
                registry.LEARNERS[learner].options, f"an option of {learner}",
            )
            if options.get("init") == "bc" and self.vocab is not None and not self.vocab.experts:
                at = next(a for a in named if a.name.value == "init")
                self.report("E118", f"init = bc clones a scripted expert, and env {self.vocab.name} has none", at.span,
                            "train it from scratch (drop `init`), or give its policy as checkpoint(...) or rule(...)")
            if "demos" in options and options.get("init") != "bc":
                at = next(a for a in named if a.name.value == "demos")
                self.report("E107", "'demos' counts expert episodes for init = bc", at.span, "add `init = bc` or drop it")
            if not has_reward:
                self.report("E110", f"task '{task.name.value}' is trained but declares no reward", call.span,
                            "add `reward = ...` or give a checkpoint or rule policy")
                return None
            return ir.TrainSource(learner=learner, options=options)
        if func == "checkpoint":
            return self._checkpoint(call, positional, named)
        if func in ("rule", "module"):
            example = 'rule("mypkg.rules:policy")' if func == "rule" else 'module("mypkg.nets:make")'
            if len(call.args) != 1 or named or positional[0].value.kind != "string":
                self.report("E108", f"{func} takes one quoted string", call.span, f"as in {example}")
                return None
            arg = positional[0].value
            text = str(arg.value)
            if not _RULE_REF.match(text):
                what = "rule reference" if func == "rule" else "module factory reference"
                self.report("E108", f"'{text}' is not a {what}", arg.span, 'write "package.module:function"')
                return None
            module, function = text.split(":")
            if func == "rule":
                return ir.RuleSource(module=module, function=function)
            return ir.ModuleSource(module=module, function=function)
        self.report("E108", f"unknown policy source '{func}'", call.func.span,
                    'a policy is train(learner, ...), checkpoint("path"), rule("module:function") or '
                    'module("module:function")')
        return None

    def _checkpoint(self, call: ast.Call, positional: list[ast.Arg], named: list[ast.Arg]) -> ir.CheckpointSource | None:
        """``checkpoint("path")`` or ``checkpoint("path", arch = NAME)``: E108 for a malformed call, E107
        for an unknown or repeated option, E119 for an unknown architecture, E120 for ``arch`` on a
        Stable-Baselines3 ``.zip`` (known by its suffix: the file is never opened), E109 for a missing
        file. Each is reported; the source is built only when there is none."""
        if len(positional) != 1 or positional[0].value.kind != "string" or call.args[0] is not positional[0]:
            self.report("E108", "checkpoint takes one quoted path, then named options", call.span,
                        'as in checkpoint("policies/t1.pt") or checkpoint("agent.pt", arch = nature_cnn)')
            return None
        arg = positional[0].value
        text = str(arg.value)
        reported = len(self.diags)
        options = self._settings((ast.Setting(span=a.span, key=a.name, value=a.value) for a in named),
                                 registry.CHECKPOINT_OPTIONS, "an option of checkpoint")
        arch = options.get("arch")
        if arch is not None:
            at = next(a for a in named if a.name.value == "arch").value
            if arch not in registry.NETWORK_ARCHS:
                self.report("E119", f"unknown network architecture '{arch}'", at.span,
                            _did_you_mean(arch, registry.NETWORK_ARCHS, "architectures"))
            elif text.lower().endswith(registry.CHECKPOINT_ZIP_SUFFIX):
                self.report("E120", f"'{text}' is a Stable-Baselines3 model, which carries its own architecture",
                            at.span, "drop `arch`: the zip's policy is rebuilt from its own data")
        path = self.path.parent / text  # an absolute `text` stays as it is
        if not path.is_file():
            self.report("E109", f"checkpoint '{text}' does not exist", arg.span,
                        f"looked for {path}; paths are relative to the .kpr file")
            return None
        if len(self.diags) > reported:
            return None
        return ir.CheckpointSource(path=path.resolve(), arch=arch)

    # ---- rule sets and formulas --------------------------------------------------------------

    def _rule_sets(self, decls, tasks: dict[str, ir.Task], main: str | None) -> dict[str, ir.RuleSet]:
        declared = set(tasks) | ({main} if main else set())
        # Names of every task declaration, even the ones with errors, so they do not also count as undefined.
        declared |= {d.name.value for d in decls if isinstance(d, ast.TaskDecl)}
        rank = {t: i for i, t in enumerate(t for t in tasks if t != main)}  # a rule set lists its tasks in this order
        declared_sorted = tuple(sorted(declared))
        out: dict[str, ir.RuleSet] = {}
        first: dict[str, Span] = {}
        for d in decls:
            if not isinstance(d, (ast.RulesDecl, ast.SubsetDecl, ast.SampleDecl)):
                continue
            name = d.name.value
            if name in first:
                self.report("E101", f"rule set '{name}' is declared twice", d.name.span,
                            f"first declared on line {first[name].line}")
                continue
            first[name] = d.span
            reported = len(self.diags)
            if isinstance(d, ast.SampleDecl):
                sampled = self._sample(d, out, rank)
                if sampled is not None:
                    out[name] = sampled
                else:
                    self.flawed_rule_sets.add(name)
                continue
            formulas = (self._formulas(d, declared, declared_sorted, main) if isinstance(d, ast.RulesDecl)
                        else self._subset(d, out))
            if formulas is None or any(x.severity == "error" for x in self.diags[reported:]) or (
                    isinstance(d, ast.SubsetDecl) and (d.base.value in self.flawed_rule_sets
                                                       or len(formulas) < len(d.members))):
                self.flawed_rule_sets.add(name)
            if formulas is None:
                continue
            if not (d.formulas if isinstance(d, ast.RulesDecl) else d.members):
                self.report("W208", f"rule set '{name}' holds no formula", d.name.span)
            used = {t for f in formulas for t in f.tasks if t in rank}
            out[name] = ir.RuleSet(name=name, formulas=tuple(formulas), tasks=tuple(sorted(used, key=rank.__getitem__)),
                                   span=d.span)
        return out

    def _base(self, name: ast.Name, known: dict[str, ir.RuleSet]) -> ir.RuleSet | None:
        """The rule set a subset or a sample is taken from (declared before it), or None after E103."""
        base = known.get(name.value)
        if base is None and name.value not in self.flawed_rule_sets:  # else reported at its declaration
            self.report("E103", f"no rule set '{name.value}' is declared before this line", name.span,
                        self.suggest(name.value, known, "rule sets declared so far"))
        return base

    def _sample(self, d: ast.SampleDecl, known: dict[str, ir.RuleSet], rank: dict[str, int]) -> ir.RuleSet | None:
        """``rules low = sample(high, formulas = 2, tasks = 4, draws = 5, seed = 0)`` (`kprlang.levels`)."""
        call = d.call
        if call.func.value != "sample":
            self.report("E117", f"'{call.func.value}' does not make a rule set", call.func.span,
                        "a rule set is `{ r1: ... }`, `base[r1, r2]` or `sample(base, formulas = n, ...)`")
            return None
        positional = [a for a in call.args if a.name is None]
        if len(positional) != 1 or positional[0].value.kind != "name":
            self.report("E117", "sample takes one rule set name, then named arguments", call.span,
                        "as in sample(high, formulas = 2, tasks = 4, draws = 5)")
            return None
        base_name = positional[0].value
        base = self._base(ast.Name(span=base_name.span, value=str(base_name.value)), known)
        reported = len(self.diags)
        values = self._settings((ast.Setting(span=a.span, key=a.name, value=a.value) for a in call.args if a.name),
                                registry.SAMPLE_PARAMS, "an argument of sample")
        if base is None or len(self.diags) > reported:
            return None
        if "formulas" not in values:
            self.report("E117", "sample needs `formulas = n`, the formulas in each draw", call.span)
            return None
        if base.sample is not None:
            self.report("E117", f"rule set '{base.name}' is itself sampled", base_name.span,
                        "sample from a rule set written out or a subset of one")
            return None
        if base.name in self.flawed_rule_sets:  # its error is reported; its formulas are not all there to draw from
            return None
        spec = ir.Sample(base=base.name, formulas=values["formulas"], tasks=values.get("tasks"),
                         draws=values["draws"], seed=values["seed"])
        try:
            chosen = draw_subsets([frozenset(t for t in f.tasks if t in rank) for f in base.formulas],
                                  spec.formulas, spec.tasks, spec.draws, spec.seed)
        except SampleError as e:
            self.report("E117", f"cannot sample rule set '{base.name}': {e}", call.span)
            return None
        picked = sorted({i for c in chosen for i in c})
        formulas = tuple(base.formulas[i] for i in picked)
        used = {t for f in formulas for t in f.tasks if t in rank}
        return ir.RuleSet(name=d.name.value, formulas=formulas, tasks=tuple(sorted(used, key=rank.__getitem__)),
                          span=d.span, sample=spec,
                          draws=tuple(tuple(base.formulas[i].name for i in c) for c in chosen))

    def _subset(self, d: ast.SubsetDecl, known: dict[str, ir.RuleSet]) -> list[ir.Formula] | None:
        base = self._base(d.base, known)
        if base is None:
            return None
        if base.name not in self.by_name:
            self.by_name[base.name] = {f.name: f for f in base.formulas}
        by_name = self.by_name[base.name]
        declared = self.formula_names.get(base.name, by_name.keys())
        out: list[ir.Formula] = []
        seen: set[str] = set()
        for m in d.members:
            if m.value in seen:
                self.report("E101", f"formula '{m.value}' is listed twice", m.span)
            elif m.value in declared and m.value not in by_name:
                seen.add(m.value)  # declared with an error, reported there
            elif m.value not in by_name:
                self.report("E103", f"rule set '{base.name}' has no formula '{m.value}'", m.span,
                            self.suggest(m.value, declared, f"formulas of {base.name}"))
            else:
                seen.add(m.value)
                out.append(by_name[m.value])
        return out

    def _formulas(self, d: ast.RulesDecl, declared: set[str], declared_sorted: tuple[str, ...],
                  main: str | None) -> list[ir.Formula]:
        out: list[ir.Formula] = []
        first: dict[str, Span] = {}
        self.formula_names[d.name.value] = first.keys()
        linted: list[tuple[ast.FormulaDecl, tuple[str, ...], int]] = []  # and its tasks, its size
        for f in d.formulas:
            name = f.name.value
            if name in first:
                self.report("E101", f"formula '{name}' is declared twice in rule set '{d.name.value}'",
                            f.name.span, f"first declared on line {first[name].line}")
                continue
            first[name] = f.span
            variables, size = _occurrences(f.expr)
            names = tuple(dict.fromkeys(v.name for v in variables))
            self.mentioned.update(names)
            undefined = [v for v in variables if v.name not in declared]
            for v in undefined:
                self.report("E102", f"undefined task '{v.name}'", v.span,
                            self.suggest(v.name, declared_sorted, "declared tasks"))
            if undefined:
                continue
            # Validated, as the other models are: with pydantic 2.14 validating (1.9 us) costs less than
            # the model_construct (3.3 us) that this hot path of big files used before.
            formula = ir.Formula(name=name, text=to_text(f.expr), tasks=names, span=f.span)
            formula._expr = f.expr
            out.append(formula)
            linted.append((f, names, size))
        self.logic.append(lints.rule_set_logic(linted, main, self.logic_left))
        return out

    # ---- experiment --------------------------------------------------------------------------

    def _experiment(self, d: ast.ExperimentDecl | None, rule_sets: dict[str, ir.RuleSet],
                    tasks: dict[str, ir.Task], main_name: str | None) -> ir.Experiment | None:
        if self.vocab is None:
            return None
        params = registry.experiment_params(self.vocab)
        values = self._settings(d.settings if d else (), params, "an experiment setting")
        if d is not None:
            for s in d.settings:
                if s.key.value != "levels":
                    continue
                for item in _items(s.value):
                    if str(item.value) not in rule_sets and str(item.value) not in self.flawed_rule_sets:
                        self.report("E103", f"no rule set '{item.value}'", item.span,
                                    self.suggest(str(item.value), [*rule_sets, *sorted(self.flawed_rule_sets)],
                                                 "rule sets"))
        levels = tuple(values.get("levels") or rule_sets)
        needing = [a for a in values["attacks"] if registry.ATTACKS[a].gradient]
        verb = "needs" if len(needing) == 1 else "need"
        main = tasks.get(main_name) if main_name else None
        if needing and main is not None and isinstance(main.policy, ir.RuleSource):  # the victim or a method
            self.report("E113", f"{' and '.join(needing)} {verb} gradients of the main policy, which is a rule",
                        main.span, "use attacks = [square] or give the main task a trained policy")
        self_span = next((item.span for s in (d.settings if d else ()) if s.key.value == "targets"
                          for item in _items(s.value)
                          if item.value == "self"), None)
        last = rule_sets.get(levels[-1]) if levels else None
        if needing and self_span is not None and last is not None and last.tasks \
                and all(isinstance(tasks[t].policy, ir.RuleSource) for t in last.tasks if t in tasks):
            # target self differentiates each method's own path; these read rule-based (constant) policies only
            blind = [m.label_for(last.name, 0) for m in registry.METHODS.values()
                     if m.selected_by in values["methods"] and m.gradient_path == ("aux",)]
            if blind:
                self.report("E114", f"under target = self, {' and '.join(needing)} {verb} gradients of "
                            f"{' and '.join(blind)} "
                            f"on rule set '{last.name}', whose tasks are all rules", self_span,
                            "train one of its tasks, drop `self` from targets, or use attacks = [square]")
        if self.has_errors:
            return None
        return ir.Experiment(
            eps=values["eps"], eps_sweep=tuple(values["eps_sweep"]), attacks=tuple(values["attacks"]),
            methods=tuple(values["methods"]), targets=tuple(values["targets"]), episodes=values.get("episodes"),
            budget=values["budget"], seed=values["seed"], seeds=tuple(values["seeds"]),
            fusion_data=values["fusion_data"], levels=levels, protocol=values["protocol"],
        )


MAX_ACTIONS = 10_000
"""The most actions a declared environment may have (`actions = N`)."""

DECLARATION_SETTINGS: tuple[vocab.Param, ...] = (
    vocab.Param(name="entry", type="str", doc="module:Class to instantiate (instead of a gymnasium id)"),
    vocab.Param(name="observation", type="choice", values=("vector", "image", "grid"), default="vector",
                doc="what an observation is: the runtime picks its network and budget family by it"),
    vocab.Param(name="learner", type="choice", values=tuple(registry.LEARNERS), default="dqn",
                doc="what `train(...)` without a learner name uses"),
    vocab.Param(name="eps", type="float", default=0.01, min=0.0, max=1.0, doc="the attacks' default radius"),
    vocab.Param(name="eps_sweep", type="float", min=0.0, max=1.0, is_list=True,
                doc="the default sweep (default: eps/2, eps, 2 eps, 5 eps)"),
    vocab.Param(name="attacks", type="choice", values=tuple(registry.ATTACKS), is_list=True, min_items=1,
                doc="the default attacks (default: all)"),
    vocab.Param(name="episodes", type="int", default=100, min=1, max=10**7,
                doc="evaluation episodes of the `paper` budget"),
)
"""The settings of an `env` block that declares its environment, besides ``actions``; any other setting
is an argument of the environment's constructor."""

_DECLARATION_NAMES = frozenset(p.name for p in DECLARATION_SETTINGS)


def _declares(decl: ast.EnvDecl) -> bool:
    """Whether an `env` block declares its environment's vocabulary: it has `event` lines or ``actions``."""
    return bool(decl.events) or any(s.key.value == "actions" for s in decl.settings)


def _partial_vocab(name: str, events: tuple[vocab.EventSig, ...], broken: set[str]) -> vocab.EnvVocab:
    """What a declaration with errors still says (its well-formed events), so that the rewards using them
    are checked, and those using its broken ones (``broken``) are not reported again."""
    return vocab.EnvVocab(name=name, gym_id="", action_meanings=(), events=events, params=(), default_learner="dqn",
                          eps=0.01, eps_sweep=(), attacks=registry.PAPER_ATTACKS, paper_episodes=1,
                          doc=f"partially declared; broken events: {', '.join(sorted(broken)) or 'none'}")


def _items(value: ast.Value | ast.ListValue) -> tuple[ast.Value, ...]:
    """A setting's values: the items of a list, or the one value."""
    return value.items if isinstance(value, ast.ListValue) else (value,)


def _occurrences(e: ast.Formula) -> tuple[list[ast.Var], int]:
    """The task occurrences of ``e``, left to right, and its number of nodes (tasks and operators)."""
    variables: list[ast.Var] = []
    size = 0
    for node in walk(e):
        size += 1
        if isinstance(node, ast.Var):
            variables.append(node)
    return variables, size


def check(file: ast.File) -> tuple[ir.Program | None, list[Diagnostic]]:
    """All diagnostics of ``file`` (in source order) and its Program when there is no error."""
    c = _Checker(file)
    program = c.run()
    diags = sorted(c.diags, key=lambda d: (d.span.line, d.span.col, d.code))
    return program, diags


def vocabulary(file: ast.File) -> vocab.EnvVocab | None:
    """The vocabulary the file's (first) `env` declaration resolves to, whatever errors the rest of the file
    has: a built-in one, an installed package's, or the one the file declares (its well-formed events only,
    when that declaration has errors); None without an `env` or for an unknown one. What an editor
    describes and completes events from (`kprlang.lsp`)."""
    env = next((d for d in file.decls if isinstance(d, ast.EnvDecl)), None)
    if env is None:
        return None
    c = _Checker(file)
    c._env(env)
    return c.vocab
