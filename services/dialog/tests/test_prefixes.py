"""The dialog's per-source prefix decoders beside the assembler: EXECUTE decodes from the prefix
(identically to decoding the whole), DELETE and a restart drop it, anything unexpected decodes whole."""

import pytest

from services.dialog.assembler import Accepted, Cleared, Completed, UtteranceAssembler
from services.dialog.candidates import observations_of
from services.dialog.decoder import decode
from services.dialog.hmm import load_model
from services.dialog.prefixes import PrefixDecoders
from shared.contract.language import load_language
from shared.contract.messages import TokenObservation

K = 16


@pytest.fixture(scope="module")
def model():
    return load_model()


def feed(assembler, prefixes, source, tokens, modality="keyboard", first_seq=0):
    """The dialog service's handling of each token; the decodings of completed utterances."""
    decoded = []
    for seq, token in enumerate(tokens, start=first_seq):
        observation = TokenObservation(source=source, seq=seq, stamp=1.0, modality=modality, token=token)
        event = assembler.feed(observation, source, 0.0)
        if isinstance(event, Accepted):
            (prefixes.started if event.started else prefixes.advanced)(source, observation)
        elif isinstance(event, Cleared):
            prefixes.drop(source)
        elif isinstance(event, Completed):
            decoded.append((event, prefixes.completed(source, event.observations, event.utterance.modality)))
    return decoded


def same(a, b):
    assert [(c.tokens, c.posterior) for c in a.candidates] == [(c.tokens, c.posterior) for c in b.candidates]
    assert a.log_evidence == b.log_evidence


def test_delete_and_a_second_source_between_tokens_still_decode_each_utterance_from_its_prefix(model):
    assembler, prefixes = UtteranceAssembler(load_language()), PrefixDecoders(model, K, 0.99)
    feed(assembler, prefixes, "a", ["LEFT", "9", "DELETE", "FORWARD", "3"])
    feed(assembler, prefixes, "b", ["UP", "PICTURE"], modality="gesture")
    (event, decoding), = feed(assembler, prefixes, "a", ["PICTURE", "EXECUTE"], first_seq=5)
    assert event.utterance.observed == ("FORWARD", "3", "PICTURE", "EXECUTE")
    same(decoding, decode(model, observations_of(event.observations), "keyboard", K, target_mass=0.99))
    assert (prefixes.incremental, prefixes.whole) == (1, 0) and len(prefixes) == 1  # b is still in progress


def test_a_restart_a_refused_token_or_a_modality_change_falls_back_to_the_whole_utterance(model):
    assembler, prefixes = UtteranceAssembler(load_language()), PrefixDecoders(model, K, None)
    feed(assembler, prefixes, "a", ["FORWARD", "3"], modality="keyboard")
    [(event, decoding)] = feed(assembler, prefixes, "a", ["EXECUTE"], modality="gesture", first_seq=2)
    same(decoding, decode(model, observations_of(event.observations), "gesture", K))
    feed(assembler, prefixes, "g", ["FORWARD"], modality="gesture")
    with pytest.raises(ValueError, match="not observable"):  # 7 has no gesture sector: decoded whole, the same error
        feed(assembler, prefixes, "g", ["7", "EXECUTE"], modality="gesture", first_seq=1)
    assert prefixes.whole == 2 and prefixes.incremental == 0
    # A restart at #0 is a new utterance: the old prefix goes.
    feed(assembler, prefixes, "r", ["LEFT", "3"])
    [(event, decoding)] = feed(assembler, prefixes, "r", ["UP", "EXECUTE"])
    assert event.utterance.observed == ("UP", "EXECUTE") and prefixes.incremental == 1
    same(decoding, decode(model, observations_of(event.observations), "keyboard", K))


def test_the_look_ahead_is_the_answer_only_when_a_plain_execute_follows_it(model):
    assembler, prefixes = UtteranceAssembler(load_language()), PrefixDecoders(model, K, 0.99)
    feed(assembler, prefixes, "a", ["FORWARD", "3"])
    ahead = prefixes.look_ahead()  # one utterance waited; none waits now
    assert (ahead.source, ahead.last_seq, ahead.more) == ("a", 1, False) and ahead.decoding.candidates
    assert prefixes.look_ahead() is None
    feed(assembler, prefixes, "a", ["PICTURE"], first_seq=2)  # a token after it: that look-ahead is stale
    while (ahead := prefixes.look_ahead()) is not None:
        assert ahead.last_seq == 2
    [(event, decoding)] = feed(assembler, prefixes, "a", ["EXECUTE"], first_seq=3)
    assert prefixes.looked_ahead == 1
    same(decoding, decode(model, observations_of(event.observations), "keyboard", K, target_mass=0.99))
    # An EXECUTE with evidence of its own is not the plain one looked ahead for: decoded from the prefix.
    feed(assembler, prefixes, "b", ["UP", "GPSFIX"])
    prefixes.look_ahead()
    observation = TokenObservation(source="b", seq=2, stamp=1.0, modality="keyboard", token="EXECUTE", likelihood={"EXECUTE": 0.7, "STOP": 0.3})
    event = assembler.feed(observation, "b", 0.0)
    decoding = prefixes.completed("b", event.observations, "keyboard")
    assert (prefixes.looked_ahead, prefixes.incremental) == (1, 1)
    same(decoding, decode(model, observations_of(event.observations), "keyboard", K, target_mass=0.99))
