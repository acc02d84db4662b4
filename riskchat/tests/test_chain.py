"""The chain fed token by token, with the dialog's look-ahead and the decision's speculation,
decides what the whole-utterance chain decides."""

import numpy as np
import pytest

from riskchat.bench.e2e import consistent_program, expressible_numbers
from riskchat.chain import AsEntered, InProcessChain
from shared import paper


@pytest.fixture(scope="module")
def chain():
    return InProcessChain.build()


def decided(outcome):
    d = outcome.decision
    return d.action, d.program, d.posterior, d.cost, [(c.tokens, c.posterior, c.cost) for c in d.candidates]


@pytest.mark.parametrize("modality", ["keyboard", "gesture", "fiducial"])
@pytest.mark.parametrize("look_ahead", [True, False])
def test_entered_token_by_token_the_decision_is_the_whole_chains(chain, modality, look_ahead):
    rng = np.random.default_rng([11, look_ahead])
    numbers = expressible_numbers(modality)
    programs = [consistent_program(n, rng, numbers) for n in (6, 14)] + [consistent_program(8, rng, numbers, follow=True)]
    if modality == "keyboard":
        programs.append(list(paper.TABLE_I_PROGRAM_2))
    entered = AsEntered(chain)
    for tokens in programs:
        entered.enter(tokens[:-1], modality, look_ahead)
        candidate_set, outcome = entered.execute()
        _, _, whole = chain.decide(tokens, modality)
        assert candidate_set.utterance.observed == tuple(tokens)
        got, want = decided(outcome), decided(whole)
        assert got[:3] == want[:3] and [c[:2] for c in got[4]] == [c[:2] for c in want[4]]
        # A FOLLOW's cost comes from a float32 loop over its batch (1e-7 relative): the same to that
        assert got[3] == pytest.approx(want[3], rel=1e-6) and [c[2] for c in got[4]] == pytest.approx([c[2] for c in want[4]], rel=1e-6)
    if look_ahead:
        assert entered.speculation.hits > 0 and entered.prefixes.looked_ahead == len(programs)
    else:
        assert entered.speculation.hits == 0 and entered.prefixes.incremental == len(programs)
