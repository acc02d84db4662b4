from services.dialog.assembler import Accepted, AnswerToken, Cleared, Completed, UtteranceAssembler
from shared.language import load_language
from shared.messages import TokenObservation

PROGRAM = "FORWARD 3 PICTURE EXECUTE".split()


def observation(token, seq, source="kb"):
    return TokenObservation(source=source, seq=seq, stamp=float(seq), modality="keyboard", token=token)


def feed_all(assembler, tokens, source="kb", start=0, skip=()):
    events = []
    for offset, token in enumerate(tokens):
        if start + offset not in skip:
            events.append(assembler.feed(observation(token, start + offset, source)))
    return events


def test_execute_completes_an_utterance_with_its_stamps():
    events = feed_all(UtteranceAssembler(load_language()), PROGRAM)
    assert all(isinstance(e, Accepted) for e in events[:-1])
    done = events[-1]
    assert isinstance(done, Completed) and done.utterance.observed == tuple(PROGRAM) and done.utterance.complete
    assert (done.utterance.started_at, done.utterance.ended_at) == (0.0, 3.0)


def test_a_gap_marks_the_utterance_incomplete():
    done = feed_all(UtteranceAssembler(load_language()), PROGRAM, skip={1})[-1]
    assert not done.utterance.complete and "tokens 1..1" in done.utterance.issue


def test_delete_restarts_and_duplicates_are_ignored():
    assembler = UtteranceAssembler(load_language())
    assert isinstance(feed_all(assembler, ["LEFT", "DELETE"])[-1], Cleared)
    assert assembler.feed(observation("LEFT", 1)) is None  # a re-delivery of seq 1
    done = feed_all(assembler, PROGRAM, start=2)[-1]
    assert done.utterance.observed == tuple(PROGRAM)


def test_sources_never_mix():
    assembler = UtteranceAssembler(load_language())
    feed_all(assembler, ["LEFT", "9"], source="diver")
    done = feed_all(assembler, PROGRAM, source="laptop")[-1]
    assert done.utterance.observed == tuple(PROGRAM)
    assert assembler.pending("diver") == ("LEFT", "9")


def test_answers_are_never_part_of_an_utterance_nor_held():
    """YES/NO are bound by the robot's screen to the question it shows; the dialog keeps none."""
    assembler = UtteranceAssembler(load_language())
    feed_all(assembler, ["FORWARD", "3"])
    answer = assembler.feed(observation("YES", 2))
    assert isinstance(answer, AnswerToken) and answer.observation.token == "YES"
    done = feed_all(assembler, ["PICTURE", "EXECUTE"], start=3)[-1]
    assert done.utterance.observed == tuple(PROGRAM)


def test_delete_reports_the_observation_that_cleared():
    assembler = UtteranceAssembler(load_language())
    cleared = feed_all(assembler, ["LEFT", "3", "DELETE"])[-1]
    assert isinstance(cleared, Cleared) and cleared.discarded == 2 and cleared.observation.seq == 2
