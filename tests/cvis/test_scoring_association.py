"""Association scoring (cvis.scoring.score_association): every actuation and every accepted crossing of a vehicle
is counted once, in one bucket, and ``own`` is the population of ``correct`` + ``missed``."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from cvis.scoring import AcceptedCrossing, Actuation, AssociationScore, score_association

T0 = 1_700_000_000_000_000_000
OFFSET = 97_000_000_000  # common clock - sim clock
S = 1_000_000_000


def _act(loop: str, t_s: float, *who: str) -> Actuation:
    return Actuation(loop, T0 + round(t_s * S), who)


def _took(loop: str, t_s: float, rsu: str = "rsu_I1") -> AcceptedCrossing:
    return AcceptedCrossing(rsu, loop, T0 + OFFSET + round(t_s * S))


def _check(score: AssociationScore, actuations: list[Actuation], accepted: list[AcceptedCrossing]) -> None:
    mine = [a for a in actuations if score.vehicle_id in a.vehicle_ids]
    assert score.own == len(score.correct) + len(score.missed), score
    assert len(score.correct) + len(score.missed) + len(score.undecided) == len(mine), score
    assert len(score.correct) + len(score.wrong) + len(score.unknown) == len(accepted), score


def test_an_accepted_crossing_near_the_end_of_the_run_counts_in_own() -> None:
    # the SUMO run's "13 correct of 12": a crossing accepted after decided_before was correct but not in own
    acts = [_act("lp_a", 10.0, "a"), _act("lp_b", 50.0, "a")]
    accepted = {"a": [_took("lp_a", 10.0), _took("lp_b", 50.0)]}
    score = score_association(["a"], accepted, acts, OFFSET, t0_ns=T0, decided_before_ns=T0 + 40 * S)["a"]
    assert [c[0] for c in score.correct] == ["lp_a", "lp_b"]
    assert score.own == 2 and score.missed == () and score.undecided == ()
    _check(score, acts, accepted["a"])


def test_a_late_crossing_not_accepted_is_undecided_not_missed() -> None:
    acts = [_act("lp_a", 10.0, "a"), _act("lp_b", 30.0, "a"), _act("lp_c", 50.0, "a")]
    accepted = {"a": [_took("lp_a", 10.0)]}
    score = score_association(["a"], accepted, acts, OFFSET, t0_ns=T0, decided_before_ns=T0 + 40 * S)["a"]
    assert score.own == 2 and score.missed == (("lp_b", 30.0),) and score.undecided == (("lp_c", 50.0),)
    _check(score, acts, accepted["a"])
    # without a limit every actuation is decided
    every = score_association(["a"], accepted, acts, OFFSET, t0_ns=T0)["a"]
    assert every.own == 3 and len(every.missed) == 2 and every.undecided == ()


def test_two_accepted_crossings_of_one_actuation_count_it_once() -> None:
    acts = [_act("lp_a", 10.0, "a")]
    accepted = {"a": [_took("lp_a", 10.0), _took("lp_a", 10.001, rsu="rsu_I2")]}  # both nearest to the one
    score = score_association(["a"], accepted, acts, OFFSET, t0_ns=T0)["a"]
    assert score.own == 1 and len(score.correct) == 1 and score.unknown == (("lp_a", 10.001),)
    _check(score, acts, accepted["a"])


def test_two_accepted_crossings_of_another_cars_actuation_are_one_wrong_acceptance() -> None:
    acts = [_act("lp_a", 10.0, "b")]
    accepted = {"a": [_took("lp_a", 10.0), _took("lp_a", 10.001, rsu="rsu_I2")]}
    score = score_association(["a", "b"], accepted, acts, OFFSET, t0_ns=T0)["a"]
    assert score.wrong == (("lp_a", 10.0, ("b",)),) and score.unknown == (("lp_a", 10.001),)
    _check(score, acts, accepted["a"])


def test_a_shared_actuation_is_each_cars_own() -> None:
    acts = [_act("lp_a", 10.0, "a", "b")]
    accepted = {"a": [_took("lp_a", 10.0)]}
    scores = score_association(["a", "b"], accepted, acts, OFFSET, t0_ns=T0)
    assert scores["a"].own == 1 and len(scores["a"].correct) == 1
    assert scores["b"].own == 1 and scores["b"].missed == (("lp_a", 10.0),)


LOOPS = ("lp_a", "lp_b", "lp_c")
VEHICLES = ("a", "b", "c")


@st.composite
def _runs(draw: st.DrawFn) -> tuple[list[Actuation], dict[str, list[AcceptedCrossing]], int | None]:
    acts = [Actuation(draw(st.sampled_from(LOOPS)), T0 + draw(st.integers(0, 60_000)) * 1_000_000,
                      tuple(draw(st.sets(st.sampled_from(VEHICLES), min_size=1, max_size=2))))
            for _ in range(draw(st.integers(0, 12)))]
    accepted: dict[str, list[AcceptedCrossing]] = {}
    for vid in VEHICLES:
        took: list[AcceptedCrossing] = []
        for _ in range(draw(st.integers(0, 8))):
            near: bool = draw(st.booleans())
            if acts and near:  # near an actuation (within the tolerance or not)
                a = draw(st.sampled_from(acts))
                t = a.on_time_ns + OFFSET + draw(st.integers(-3_000_000, 3_000_000))
                c = AcceptedCrossing(draw(st.sampled_from(("rsu_I1", "rsu_I2"))), a.loop_id, t)
            else:
                c = AcceptedCrossing("rsu_I1", draw(st.sampled_from(LOOPS)),
                                     T0 + OFFSET + draw(st.integers(0, 60_000)) * 1_000_000)
            if c not in took:  # accepted_crossings gives distinct provenances
                took.append(c)
        accepted[vid] = took
    decided = draw(st.one_of(st.none(), st.integers(0, 60_000).map(lambda ms: T0 + ms * 1_000_000)))
    return acts, accepted, decided


@settings(max_examples=300, deadline=None)
@given(_runs())
def test_every_crossing_is_counted_once_in_one_bucket(run: tuple[list[Actuation], dict[str, list[AcceptedCrossing]],
                                                                 int | None]) -> None:
    acts, accepted, decided = run
    scores = score_association(VEHICLES, accepted, acts, OFFSET, t0_ns=T0, decided_before_ns=decided)
    for vid, score in scores.items():
        _check(score, acts, accepted[vid])
        if decided is not None:
            assert all(T0 + round(t * S) <= decided + 1 for _, t in score.missed), score
            assert all(T0 + round(t * S) > decided - 1 for _, t in score.undecided), score
