"""dialog as a real process: tokens in, CandidateSets and answers out."""

import msgpack

from shared.messages import CandidateSet, ServiceError, TokenObservation, UtteranceCleared, now
from tests.helpers import expect_error, publish_when_heard, put_raw_when_heard, recv_matching

PROGRAM_1 = "FORWARD 3 PICTURE LEFT 3 PICTURE UP GPSFIX GPSBEARING EXECUTE".split()


class Keyboard:
    def __init__(self, bus, source="kb"):
        self.bus, self.source, self.seq = bus, source, 0
        self.publisher = bus.publisher(bus.keys.tokens, TokenObservation)
        assert self.publisher.wait_for_subscribers(10)

    def say(self, tokens, skip=()):
        for token in tokens:
            if self.seq not in skip:
                self.publisher.put(TokenObservation(source=self.source, seq=self.seq, stamp=now(), modality="keyboard", token=token))
            self.seq += 1


def test_an_utterance_becomes_consistent_candidates_with_posteriors(bus, start_service):
    start_service("dialog")
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    Keyboard(bus).say(PROGRAM_1)
    result = recv_matching(candidates, lambda c: True)
    assert result is not None
    assert result.utterance.observed == tuple(PROGRAM_1) and result.utterance.complete
    assert result.candidates[0].tokens == tuple(PROGRAM_1)
    assert 0.9 < result.candidates[0].posterior <= 1.0
    posteriors = [c.posterior for c in result.candidates]
    assert posteriors == sorted(posteriors, reverse=True) and sum(posteriors) <= 1.0 + 1e-9
    assert result.covered_mass == __import__("pytest").approx(sum(posteriors), abs=1e-6)


def test_delete_restarts_and_a_lost_token_marks_the_utterance_incomplete(bus, start_service):
    start_service("dialog")
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    keyboard = Keyboard(bus)
    keyboard.say(["LEFT", "9", "DELETE"] + PROGRAM_1)
    result = recv_matching(candidates, lambda c: True)
    assert result.utterance.observed == tuple(PROGRAM_1)
    keyboard.say(PROGRAM_1, skip={keyboard.seq + 2})
    gap = recv_matching(candidates, lambda c: True)
    assert gap is not None and not gap.utterance.complete and "lost" in gap.utterance.issue


def test_answers_are_not_the_dialogs_and_delete_is_announced(bus, start_service):
    """YES/NO never enter an utterance (the robot's screen binds them); DELETE supersedes questions."""
    start_service("dialog")
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    cleared = bus.subscription(bus.keys.dialog_cleared, UtteranceCleared)
    keyboard = Keyboard(bus)
    keyboard.say(["LEFT", "9", "DELETE"])
    announced = recv_matching(cleared, lambda c: c.source == keyboard.source)
    assert announced is not None and announced.discarded == 2
    keyboard.say(PROGRAM_1[:3] + ["YES"] + PROGRAM_1[3:])
    result = recv_matching(candidates, lambda c: c.utterance.source == keyboard.source)
    assert result.utterance.observed == tuple(PROGRAM_1)


def test_malformed_and_mistyped_tokens_give_errors_and_dialog_keeps_serving(bus, start_service):
    start_service("dialog")
    errors = bus.subscription(bus.keys.errors, ServiceError)
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    put_raw_when_heard(bus, bus.keys.tokens, b"\xff\xff", TokenObservation)
    expect_error(errors, "dialog", "msgpack")
    bad = TokenObservation(source="kb", seq=0, stamp=now(), modality="keyboard", token="FORWARD").model_dump()
    bus.put_raw(bus.keys.tokens, msgpack.packb({"schema": "TokenObservation", "version": 1, "data": {**bad, "token": "JUMP"}}))
    expect_error(errors, "dialog", "token: Input should be")
    bus.put_raw(bus.keys.tokens, msgpack.packb({"schema": "TokenObservation", "version": 9, "data": bad}))
    expect_error(errors, "dialog", "version 9")
    Keyboard(bus, source="kb2").say(PROGRAM_1)
    assert recv_matching(candidates, lambda c: c.utterance.source == "kb2") is not None
