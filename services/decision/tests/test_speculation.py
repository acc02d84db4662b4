"""Speculative pricing's bookkeeping, and the property it rests on: a program's assessment does not
depend on the batch it is priced in."""

import pytest

from shared import paper
from services.decision.speculation import PricedPrograms, Speculation
from shared.contract.messages import ProgramAssessment
from shared.robot.pricing import BatchPricer

PLAIN = [paper.TABLE_I_PROGRAM_1, paper.TABLE_I_PROGRAM_2, ("RIGHT", "6", "FORWARD", "3", "EXECUTE")]
FOLLOW = [("TUNETRACKER", "FOLLOW", "3", "PICTURE", "EXECUTE"), ("TUNETRACKER", "FOLLOW", "6", "EXECUTE")]


def priced(cost: float) -> ProgramAssessment:
    return ProgramAssessment(cost=cost)


def test_a_program_costs_the_same_alone_and_in_any_batch():
    """Bit for bit without FOLLOW; a FOLLOW's range loop runs in float32 over the batch
    (shared/robot/kinematics/model.py, 1e-7 relative by design), so its cost moves by that much
    with its companions whether it is priced ahead or not."""
    pricer = BatchPricer()
    for assessor_set in ("user-study", "field"):
        together = pricer.price(assessor_set, PLAIN + FOLLOW, trajectory_points=32)
        reversed_batch = pricer.price(assessor_set, list(reversed(PLAIN + FOLLOW)), trajectory_points=32)[::-1]
        alone = [pricer.price(assessor_set, [program], trajectory_points=32)[0] for program in PLAIN + FOLLOW]
        assert together[: len(PLAIN)] == alone[: len(PLAIN)] == reversed_batch[: len(PLAIN)]
        for a, b, c in zip(together[len(PLAIN):], alone[len(PLAIN):], reversed_batch[len(PLAIN):]):
            assert a.cost == pytest.approx(b.cost, rel=1e-6) == c.cost and a.cost_risk == pytest.approx(b.cost_risk, rel=1e-6) == c.cost_risk


def test_the_cache_is_bounded_least_recently_used_and_keeps_no_unpriced_program():
    cache = PricedPrograms(capacity=2)
    cache.store([("A",), ("B",)], [priced(1.0), priced(2.0)])
    assert cache.get(("A",)).cost == 1.0  # A is now the most recently used
    cache.store([("C",), ("D",)], [priced(3.0), None])
    assert len(cache) == 2 and ("B",) not in cache and ("A",) in cache and ("D",) not in cache
    cache.store([("E",)], [ProgramAssessment(cost=None, error="not a program")])
    assert ("E",) not in cache


def test_the_newest_look_ahead_replaces_the_older_and_goes_first():
    speculation = Speculation()
    speculation.ahead("kb", [("A",), ("B",)], limit=64)
    speculation.ahead("kb", [("C",), ("D",), ("C",), ("E",), ("F",)], limit=4)  # the first 4, once each
    assert speculation.waiting() == 3
    speculation.ahead("gesture", [("G",)], limit=64)
    assert speculation.next_batch() == [("G",)]  # the newest look-ahead first
    assert speculation.next_batch() == [("C",), ("D",), ("E",)]  # F was beyond the limit
    assert speculation.next_batch() == [] and speculation.waiting() == 0
    speculation.ahead("gesture", [("H",)], limit=64)
    speculation.drop("gesture")  # a DELETE or a new utterance
    assert speculation.next_batch() == [] and speculation.waiting() == 0


def test_what_is_priced_is_not_waited_for_and_only_the_missing_are_priced_then():
    speculation = Speculation()
    asked: list = []

    def price_now(programs):
        asked.append(list(programs))
        return [priced(float(len(p))) for p in programs]

    assert speculation.speculate(price_now) == 0  # nothing waits
    speculation.ahead("kb", [("A",), ("B", "C")], limit=64)
    assert speculation.speculate(price_now) == 2 and speculation.waiting() == 0
    speculation.ahead("kb", [("A",), ("D",)], limit=64)
    assert speculation.waiting() == 1  # A is priced already
    found, ahead = speculation.price([("D",), ("B", "C"), ("A",)], price_now)
    assert [a.cost for a in found] == [1.0, 2.0, 1.0] and ahead == 2
    assert asked == [[("A",), ("B", "C")], [("D",)]] and (speculation.hits, speculation.misses) == (2, 1)
    assert speculation.price([("D",)], price_now)[1] == 1 and len(asked) == 2  # priced at EXECUTE: cached too
