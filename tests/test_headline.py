"""runtime/report/headline.py: the study's answer computed from its results (verdicts by the intervals, the
caveats that apply), and `kprc run`'s last lines on a fresh run and a cached rerun."""

from __future__ import annotations

from runtime.report.headline import built_text, caveats, headline, verdict
from runtime.results import Aggregate, Results, Row


def _agg(method: str, iqm: float, lo: float, hi: float, target: str = "main", level: str | None = None) -> Aggregate:
    return Aggregate(method=method, level=level, target=target, score="normalized_return", iqm=iqm, ci_low=lo, ci_high=hi)


def _results(aggregates: list[Aggregate], seeds: tuple[int, ...] = (0, 1, 2), rows: tuple[Row, ...] = (),
             budget: str = "cpu", episodes: int = 500, training: dict | None = None) -> Results:
    return Results(program="g.kpr", env="goalgrid", budget=budget, seed=seeds[0], seeds=seeds, device="cpu",
                   episodes=episodes, ensemble_size=5, random_return=0.0, rows=rows, summary=(),
                   aggregates=tuple(aggregates), timings={}, training=training or {}, machine={})


def _row(method: str, attack: str, flip: float, level: str | None = None) -> Row:
    return Row(method=method, level=level, attack=attack, eps=0.02, target=None if attack == "none" else "main",
               episodes=500, mean_return=1.0, stderr=0.1, success_rate=None, normalized_return=1.0, flip_rate=flip,
               seed=0, budget="cpu")


def test_verdict_reads_the_intervals():
    base = _agg("ensemble", 0.95, 0.94, 0.96)
    assert verdict(_agg("kpr", 0.84, 0.80, 0.88), base, 3) == "is behind by 0.11, the intervals apart"
    assert verdict(_agg("kpr", 0.99, 0.97, 1.00), base, 3) == "is ahead by 0.04, the intervals apart"
    assert verdict(_agg("kpr", 0.93, 0.90, 0.95), base, 3) == "is level with it: the intervals overlap"
    assert verdict(_agg("kpr", 0.90, 0.90, 0.90), base, 1) == "is behind by 0.05, one seed: no interval"


def test_headline_sets_the_papers_kpr_against_main_and_the_best_baseline():
    results = _results([
        _agg("main", 0.10, 0.05, 0.15), _agg("ensemble", 0.958, 0.947, 0.963), _agg("adversarial", 0.968, 0.953, 0.979),
        _agg("kpr", 0.72, 0.70, 0.75, level="high"), _agg("kpr", 0.40, 0.30, 0.50, level="low"),
        _agg("kpr_members", 0.924, 0.864, 0.956, level="high"), _agg("mlp_fusion", 0.883, 0.85, 0.90),
        _agg("ensemble", 0.799, 0.79, 0.807, target="self"), _agg("kpr", 0.49, 0.4, 0.6, target="self", level="high"),
    ])
    first, main, self_ = headline(results, ("main", "self"), ("fgsm", "pgd"), 0.02, "high")
    assert first.startswith("Does knowledge make the policy more robust? IQM of the normalised return over fgsm, pgd "
                            "at eps 0.02, 3 seeds")
    assert main == ("  target = main: KPR (high) 0.72 [0.70, 0.75]; main policy 0.10 [0.05, 0.15]; best baseline "
                    "adversarial training 0.97 [0.95, 0.98] (KPR (high) is behind by 0.25, the intervals apart); best "
                    "with formulas KPR (high, the ensemble as TM's leaf) [beyond the paper] 0.92 [0.86, 0.96]")
    assert "best baseline ensemble (5 seeds) 0.80" in self_ and "main policy" not in self_  # no main row there


def test_caveats_each_from_the_results():
    quiet = _results([_agg("main", 1, 1, 1)], rows=(_row("main", "fgsm", 0.5),))
    assert caveats(quiet, ("fgsm",)) == []
    rows = (_row("kpr", "none", 0.0, "high"), _row("kpr", "fgsm", 0.0, "high"), _row("main", "fgsm", 0.8))
    raw = Aggregate(method="main", level=None, target="main", score="mean_return", iqm=1, ci_low=1, ci_high=1)
    said = caveats(_results([raw], seeds=(0,), rows=rows, budget="smoke", episodes=4), ("fgsm",))
    assert [c.split(":")[0].split(" (")[0] for c in said] == [
        "budget `smoke`", "normalised return undefined", "4 evaluation episodes a cell", "one seed",
        "no attack changed a single decision of KPR"]
    assert "KPR (high)" in said[-1] and "main policy" not in said[-1]


def test_a_main_policy_of_one_action_is_a_caveat():
    """The first Atari `long` run: its greedy main policy took UPLEFTFIRE on every step."""
    data = lambda share: {"states": 13406, "main_top_action": "UPLEFTFIRE", "main_top_action_share": share}  # noqa: E731
    training = {"fusion_data (seed 0)": data(1.0), "fusion_data (seed 1)": data(0.58), "TM": {"train_return": 1.0}}
    said = caveats(_results([_agg("main", 1, 1, 1)], training=training), ("fgsm",))
    assert said == ["the main policy's greedy action is UPLEFTFIRE on 100% of the states of its own games "
                    "(fusion data (seed 0)): it hardly reads its input, so an attack has little to move, and every "
                    "method fitted to it learns a near-constant policy"]
    assert caveats(_results([_agg("main", 1, 1, 1)], training={"fusion_data": data(0.89)}), ("fgsm",)) == []


def test_a_method_that_plays_one_action_benign_is_a_caveat():
    """The corrected Atari `long` run: the adversarially trained copy took DOWNLEFT greedily (200 points in
    every cell, retention 1.00): named, with its share; the main policy is left to its own caveat, a cell
    stored before the share was recorded (None) and an attacked cell are not read."""
    def row(method, share, attack="none", seed=0, level=None):
        return _row(method, attack, 0.05, level).model_copy(update={"top_action": "DOWNLEFT", "top_action_share": share,
                                                                    "seed": seed})
    rows = (row("adversarial", 0.97), row("main", 1.0), row("kpr", 0.5, level="paper"), row("distillation", None),
            row("ensemble", 0.95, attack="pgd"))
    said = caveats(_results([_agg("main", 1, 1, 1)], seeds=(0,), rows=rows), ("pgd",))
    assert said == ["one seed: no interval over seeds; a difference may be the seed's", "played greedily, one action on at least 90% of the benign decisions of adversarial "
                        "training DOWNLEFT 97%: a policy that hardly reads its input keeps its return under any attack, so its retention "
                        "says nothing of robustness"]
    several = caveats(_results([_agg("main", 1, 1, 1)], seeds=(0, 1), rows=(row("adversarial", 0.9, seed=1),)), ())
    assert several == ["played greedily, one action on at least 90% of the benign decisions of adversarial "
                       "training DOWNLEFT 90% (seed 1): a policy that hardly reads its input keeps its return under any attack, so its retention "
                       "says nothing of robustness"]
    assert caveats(_results([_agg("main", 1, 1, 1)], rows=(row("adversarial", 0.89),)), ()) == []


def test_fitted_models_no_better_than_the_prior_are_a_caveat():
    """The corrected Atari `long` run at 20 fusion epochs: MLP fusion and both KPR networks took DOWNLEFT in
    every state, 63.7% held-out agreement, exactly the prior's."""
    data = {"states": 4625, "main_top_action": "DOWNLEFT", "main_top_action_share": 0.665, "prior_action": "DOWNLEFT",
            "prior_agreement": 0.637}
    training = {"fusion_data": data, "distillation": {"held_out_agreement": 0.985},
                "mlp_fusion": {"held_out_agreement": 0.637}, "kpr-paper": {"held_out_agreement": 0.646},
                "kpr-paper-no-state": {"held_out_agreement": 0.648}, "TM": {"train_return": 1991.0}}
    said = caveats(_results([_agg("main", 1, 1, 1)], training=training), ("fgsm",))
    assert said == ["kpr-paper, mlp_fusion agree with the main policy on no more held-out states than always taking "
                    "DOWNLEFT does (63.7%): they learned its most frequent action, not its decisions (underfitted, "
                    "or the auxiliary policies carry nothing of them)"]
    # several seeds: each seed's models against its own fusion data
    training = {"fusion_data (seed 0)": data, "mlp_fusion (seed 0)": {"held_out_agreement": 0.80},
                "fusion_data (seed 1)": {**data, "prior_agreement": 0.79}, "mlp_fusion (seed 1)": {"held_out_agreement": 0.80}}
    said = caveats(_results([_agg("main", 1, 1, 1)], training=training), ("fgsm",))
    assert said == ["mlp_fusion agree with the main policy on no more held-out states than always taking DOWNLEFT "
                    "does (79.0% (seed 1)): they learned its most frequent action, not its decisions (underfitted, or "
                    "the auxiliary policies carry nothing of them)"]
    # a prior of 100% (a smoke main policy of one action): only the fitted models are named, not the
    # policies, the VAE or the fusion data themselves, which have no held-out agreement
    training = {"fusion_data": {**data, "prior_action": "LEFT", "prior_agreement": 1.0}, "vae": {"held_out_loss": 1.0},
                "TM": {"train_return": 0.0}, "kpr-paper": {"held_out_agreement": 1.0}}
    said = caveats(_results([_agg("main", 1, 1, 1)], training=training), ("fgsm",))
    assert said == ["kpr-paper agree with the main policy on no more held-out states than always taking LEFT does "
                    "(100.0%): they learned its most frequent action, not its decisions (underfitted, or the auxiliary "
                    "policies carry nothing of them)"]
    # fusion data of a run before the prior was recorded: no caveat
    old = {k: v for k, v in data.items() if not k.startswith("prior")}
    assert caveats(_results([_agg("main", 1, 1, 1)], training={"fusion_data": old, "mlp_fusion": {"held_out_agreement": 0.5}}),
                   ("fgsm",)) == []


def test_built_text():
    assert built_text({}).startswith("everything reused")
    assert built_text({"eval": 3, "policies": 2}) == "made 2 policies trained, 3 evaluation cells run; the rest reused"
