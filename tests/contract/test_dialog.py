"""dialog as a real process: tokens in, CandidateSets and answers out."""

import msgpack

from shared import paper
from shared.contract.messages import CandidateSet, ConfirmationRequest, LookAhead, QuestionState, ScoredCandidate, ServiceError, TokenObservation, UtteranceEvent, now
from tests.helpers import expect_error, publish_when_heard, put_raw_when_heard, recv_matching

PROGRAM_1 = list(paper.TABLE_I_PROGRAM_1)


class Keyboard:
    """A token source: the key of its role, the id its messages name."""

    def __init__(self, bus, source="kb", role="operator"):
        self.bus, self.source, self.seq = bus, source, 0
        self.identity = bus.keys.token_identity(role, source)
        self.publisher = bus.publisher(bus.keys.tokens_of(role), TokenObservation)
        assert self.publisher.wait_for_subscribers(10)

    def say(self, tokens, skip=(), seqs=None):
        for offset, token in enumerate(tokens):
            seq = seqs[offset] if seqs else self.seq
            if seq not in skip:
                self.publisher.put(TokenObservation(source=self.source, seq=seq, stamp=now(), modality="keyboard", token=token))
            self.seq = seq + 1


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
    cleared = bus.subscription(bus.keys.dialog_utterance, UtteranceEvent)
    keyboard = Keyboard(bus)
    keyboard.say(["LEFT", "9", "DELETE"])
    started = recv_matching(cleared, lambda c: c.source == keyboard.identity and c.kind == "started")
    assert started is not None and started.seq == 0, "the first token of an utterance is announced"
    announced = recv_matching(cleared, lambda c: c.source == keyboard.identity and c.kind == "cleared")
    assert announced is not None and announced.discarded == 2
    keyboard.say(PROGRAM_1[:3] + ["YES"] + PROGRAM_1[3:])
    result = recv_matching(candidates, lambda c: c.utterance.source == keyboard.identity)
    assert result.utterance.observed == tuple(PROGRAM_1)


def test_a_number_choosing_an_open_multiple_choice_is_kept_out_of_the_next_program(bus, start_service):
    """The decision's question state is served with history: published before the dialog starts, it
    is known to the dialog before its first token (no sleep). The bridge binds "2" as the choice of
    kb's question; the dialog leaves it out of kb's next program, and keeps it in kb2's (asked nothing)."""
    asked, not_asked = bus.keys.token_identity("operator", "kb"), bus.keys.token_identity("operator", "kb2")
    options = tuple(ScoredCandidate(tokens=("FORWARD", n, "EXECUTE"), posterior=0.45, cost=1.0) for n in ("6", "9"))
    request = ConfirmationRequest(decision_id="q1", utterance_id="u1", program=options[0].tokens, question="Which did you mean?", options=options, stamp=now())
    state = QuestionState(question_id="q1", utterance_id="u1", source=asked, status="open", revision=0, seq=1, instance="decision-test", ttl_s=600.0, request=request, stamp=now())
    bus.publisher(bus.keys.confirm_state, QuestionState, history=4).put(state)
    start_service("dialog")
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    Keyboard(bus, "kb").say(["2"] + PROGRAM_1)
    chosen = recv_matching(candidates, lambda c: c.utterance.source == asked)
    assert chosen is not None and chosen.utterance.observed == tuple(PROGRAM_1)
    Keyboard(bus, "kb2").say(["2"] + PROGRAM_1)
    ordinary = recv_matching(candidates, lambda c: c.utterance.source == not_asked)
    assert ordinary is not None and ordinary.utterance.observed == ("2", *PROGRAM_1)


def test_malformed_and_mistyped_tokens_give_errors_and_dialog_keeps_serving(bus, start_service):
    start_service("dialog")
    errors = bus.subscription(bus.keys.errors, ServiceError)
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    key = bus.keys.tokens_of("operator")
    put_raw_when_heard(bus, key, b"\xff\xff", TokenObservation)
    expect_error(errors, "dialog", "msgpack")
    bad = TokenObservation(source="kb", seq=0, stamp=now(), modality="keyboard", token="FORWARD").model_dump()
    bus.put_raw(key, msgpack.packb({"schema": "TokenObservation", "version": 1, "data": {**bad, "token": "JUMP"}}))
    expect_error(errors, "dialog", "token: Input should be")
    bus.put_raw(key, msgpack.packb({"schema": "TokenObservation", "version": 9, "data": bad}))
    expect_error(errors, "dialog", "version 9")
    Keyboard(bus, source="kb2").say(PROGRAM_1)
    assert recv_matching(candidates, lambda c: c.utterance.source == "operator:kb2") is not None


def test_a_spoofed_source_or_a_seq_jump_never_joins_the_divers_utterance(bus, start_service):
    """The issue's attack: the diver shows FORWARD 3; someone on the operator's key says LEFT 9
    EXECUTE as "diver", then as "robot:diver"; a token with seq 10**15 comes on the robot's key. The
    first is an operator's utterance of its own, the second is refused, the third is refused and
    changes nothing: the diver's program is decoded whole, alone, and the diver is not silenced."""
    start_service("dialog")
    errors = bus.subscription(bus.keys.errors, ServiceError)
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    diver = Keyboard(bus, source="diver", role="robot")
    diver.say(PROGRAM_1[:2])
    Keyboard(bus, source="diver").say(["LEFT", "9", "EXECUTE"])
    other = recv_matching(candidates, lambda c: True)
    assert other.utterance.source == "operator:diver" and other.utterance.observed == ("LEFT", "9", "EXECUTE")
    Keyboard(bus, source="robot:diver").say(["LEFT"])
    assert expect_error(errors, "dialog", "token source 'robot:diver'").key == bus.keys.tokens_of("operator")
    diver.say(["LEFT"], seqs=[10**15])
    expect_error(errors, "dialog", f"token #{10**15} from robot:diver jumps more than 128 past #2")
    diver.seq = 2
    diver.say(PROGRAM_1[2:])
    result = recv_matching(candidates, lambda c: True)
    assert result.utterance.source == "robot:diver" and result.utterance.observed == tuple(PROGRAM_1)
    assert result.utterance.complete, result.utterance.issue
    assert recv_matching(candidates, lambda c: True, timeout=1.0) is None, "a third utterance"
    Keyboard(bus, source="diver", role="robot").say(PROGRAM_1)  # from #0: the source starts again
    again = recv_matching(candidates, lambda c: True)
    assert again.utterance.source == "robot:diver" and again.utterance.observed == tuple(PROGRAM_1) and again.utterance.complete


def test_between_tokens_the_dialog_publishes_what_execute_would_decode_to(bus, start_service):
    """The look-ahead of each prefix goes out on its own key; the CandidateSet EXECUTE brings lists
    the same programs as the look-ahead of the tokens before it."""
    start_service("dialog")
    ahead = bus.subscription(bus.keys.dialog_ahead, LookAhead)
    candidates = bus.subscription(bus.keys.candidates, CandidateSet)
    keyboard = Keyboard(bus)
    for token in PROGRAM_1[:-1]:
        seq = keyboard.seq
        keyboard.say([token])
        # No sleep: each token's look-ahead is waited for (the dialog has nothing else to do).
        last = recv_matching(ahead, lambda a: a.last_seq == seq)
        assert last is not None and last.source == keyboard.identity and last.programs
    keyboard.say(PROGRAM_1[-1:])
    result = recv_matching(candidates, lambda c: True)
    assert result.utterance.observed == tuple(PROGRAM_1)
    assert tuple(c.tokens for c in result.candidates) == last.programs and last.programs[0] == tuple(PROGRAM_1)
