"""The vectorised parser gives language.parse's exact outcome: the same Program, or the same error,
on consistent programs, on mutated ones and on random token strings."""

import numpy as np

from shared.contract.packed_parse import PackedParser, RowTokens
from shared.contract.language import ProgramError, load_language
from shared.contract.messages import SimulationRequest
from shared.robot.kinematics.model import random_programs

LANGUAGE = load_language()


class CountingParser(PackedParser):
    """Counts the programs handed to language.parse: the fast path must accept every consistent one."""

    slow_calls = 0

    def _slow(self, tokens):
        self.slow_calls += 1
        return super()._slow(tokens)


PARSER = CountingParser(LANGUAGE)
PLAIN = PackedParser(LANGUAGE)


def _mutated(programs, rng):
    vocabulary = LANGUAGE.vocabulary
    out = []
    for tokens in programs:
        tokens = list(tokens)
        for _ in range(int(rng.integers(1, 3))):
            where = int(rng.integers(0, len(tokens)))
            action = rng.integers(0, 3)
            if action == 0 and len(tokens) > 1:
                del tokens[where]
            elif action == 1:
                tokens.insert(where, vocabulary[int(rng.integers(0, len(vocabulary)))])
            else:
                tokens[where] = vocabulary[int(rng.integers(0, len(vocabulary)))]
        out.append(tuple(tokens))
    return out


def _outcome(result):
    return ("error", str(result)) if isinstance(result, ProgramError) else ("program", result)


def _expected(tokens):
    try:
        return ("program", LANGUAGE.parse(tokens))
    except ProgramError as exc:
        return ("error", str(exc))


def test_same_outcome_as_the_parser_on_consistent_mutated_and_random_programs():
    rng = np.random.default_rng(2024)
    consistent = [p.tokens for p in random_programs(LANGUAGE, 400, rng, min_commands=1, max_commands=14, allow_follow=True)]
    vocabulary = LANGUAGE.vocabulary
    noise = [tuple(vocabulary[int(i)] for i in rng.integers(0, len(vocabulary), int(rng.integers(1, 8)))) for _ in range(400)]
    edge = [("EXECUTE",), ("FORWARD", "EXECUTE"), ("3", "EXECUTE"), ("STOP", "3", "EXECUTE"), ("FORWARD", "3"), ("FOLLOW", "EXECUTE"),
            ("UP", "EXECUTE"), ("UP", "3", "3", "EXECUTE"), ("TUNETRACKER", "FOLLOW", "EXECUTE"), ("FOLLOW", "TUNETRACKER", "FOLLOW", "EXECUTE")]
    batch = consistent + _mutated(consistent, rng) + noise + edge
    got = []
    for start in range(0, len(batch), 1000):  # a request holds at most MAX_CANDIDATES programs
        request = SimulationRequest.pack("r", "field", batch[start : start + 1000])
        ids, offsets = request.arrays()
        got += [_outcome(r) for r in PARSER.parse(ids, offsets, request.programs())]
        assert list(RowTokens(LANGUAGE.vocabulary, ids, offsets)) == request.programs()
        assert [_outcome(r) for r in PLAIN.programs(PLAIN.parse_arrays(ids, offsets))] == got[start:]
    expected = [_expected(tokens) for tokens in batch]
    assert got == expected
    kinds = [kind for kind, _ in got]
    assert kinds.count("program") >= 400 and kinds.count("error") >= 300  # both paths exercised
    assert PARSER.slow_calls == kinds.count("error"), "a consistent program left the fast path"


def test_token_programs_parse_the_same_and_a_foreign_token_gets_the_parsers_error():
    rng = np.random.default_rng(7)
    consistent = [p.tokens for p in random_programs(LANGUAGE, 50, rng, min_commands=1, max_commands=10, allow_follow=True)]
    batch = consistent[:25] + [("FORWARD", "WARP", "EXECUTE"), ()] + _mutated(consistent[25:], rng)
    assert [_outcome(r) for r in PARSER.parse_tokens(batch)] == [_expected(tokens) for tokens in batch]
    assert PARSER.parse_tokens([]) == []
