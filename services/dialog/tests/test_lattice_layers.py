"""The lattice's layers (Viterbi scores and back pointers, forward columns with the expectation
semiring) are, bit for bit, what the straightforward computation kept here gives: each edge group
alone, its scores concatenated, its products and sums taken one group at a time in order. Corpus
programs clean and noised in every modality, with and without edits and grammar, soft evidence that
leaves layers unreachable, utterances longer than the tables' first room, and pops and pushes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.dialog import decoder as D
from services.dialog.corpus import read_corpus
from services.dialog.hmm import load_model
from services.dialog.modalities import sample_observations

MODALITIES = ("keyboard", "gesture", "fiducial")


@pytest.fixture(scope="module")
def model():
    return load_model()


def reference_groups(lattice, log_e, j, c):
    """Incoming edge groups of layer (j, c), one array each, as first written."""
    channel, width = lattice.channel, lattice.max_missed + 1
    if c > 0:
        return [(j * width + c - 1, np.full(lattice.P, channel.log_missed))]
    groups = []
    for c_from in range(width):
        if j >= 1:
            groups.append(((j - 1) * width + c_from, channel.log_read_once[c_from] + log_e[j - 1]))
        if j >= 2 and channel.duplicates:
            groups.append(((j - 2) * width + c_from, channel.log_read_twice + log_e[j - 2] + log_e[j - 1]))
    return groups


def reference_layer(lattice, tables, target, groups):
    best, back, alpha, mean_log, log_scale = tables
    P, log_trans = lattice.P, lattice.log_trans
    scores = np.concatenate([best[src][:, None] + log_trans + add[None, :] for src, add in groups])
    row = np.argmax(scores, axis=0)
    best[target] = scores[row, np.arange(P)]
    back[target] = np.array([src for src, _ in groups])[row // P] * P + row % P
    parts = []
    for src, add in groups:
        if log_scale[src] == -np.inf:
            continue
        weight = np.exp(add)
        x = alpha[src] @ lattice.trans
        y = (alpha[src] * mean_log[src]) @ lattice.trans + alpha[src] @ lattice.trans_log_trans
        moment = np.where(weight > 0, weight * (y + np.where(weight > 0, add, 0.0) * x), 0.0)
        parts.append((log_scale[src], weight * x, moment))
    if not parts:
        return
    reference = max(p[0] for p in parts)
    mass = sum(np.exp(s - reference) * m for s, m, _ in parts)
    moment = sum(np.exp(s - reference) * mo for s, _, mo in parts)
    total = mass.sum()
    if total > 0:
        alpha[target], log_scale[target] = mass / total, reference + math.log(total)
        mean_log[target] = np.divide(moment, mass, out=np.zeros(P), where=mass > 0)


def reference_tables(lattice, emission):
    """(best, back, alpha, mean_log, log_scale, groups) of the lattice's product and channel over `emission`."""
    P, width, n = lattice.P, lattice.max_missed + 1, len(emission)
    layers = (n + 1) * width
    e = np.zeros((n, P))
    e[:, 1:] = emission[:, lattice.token_of[1:]]
    with np.errstate(divide="ignore"):
        log_e = np.log(e)
    tables = (np.full((layers, P), -np.inf), np.full((layers, P), D._SOURCE, dtype=np.int64), np.zeros((layers, P)),
              np.zeros((layers, P)), np.full(layers, -np.inf))
    tables[0][0, 0], tables[2][0, 0], tables[4][0] = 0.0, 1.0, 0.0
    groups = {}
    for j in range(n + 1):
        for c in range(0 if j else 1, width):
            groups[j * width + c] = reference_groups(lattice, log_e, j, c)
            reference_layer(lattice, tables, j * width + c, groups[j * width + c])
    return tables + (groups,)


def assert_same_layers(lattice, emission):
    *expected, groups = reference_tables(lattice, emission)
    used = lattice.layers
    assert used == len(expected[4])
    for name, table in zip(("best", "back", "alpha", "mean_log", "log_scale"), expected):
        got = getattr(lattice, name)[:used]
        assert got.tobytes() == table.tobytes(), name  # bit for bit, signed zeros included
    assert sorted(lattice.groups) == sorted(groups)
    for layer, reference in groups.items():
        mine = lattice.groups[layer]
        assert [src for src, _ in mine] == [src for src, _ in reference]
        assert all(a.tobytes() == b.tobytes() for (_, a), (_, b) in zip(mine, reference))


def emissions(model, modality, observations):
    channel = model.modality(modality)
    return np.array([D._emission_row(model, channel, o, j) for j, o in enumerate(observations)])


def corpus_utterances(model, modality, rng, count):
    channel = model.modality(modality)
    for program in [p for p in read_corpus() if all(channel.observable(t) for t in p)][:count]:
        yield [D.Observation(t) for t in program]
        yield [D.Observation(t) for t in sample_observations(channel, program, rng) if channel.observable(t)]


@pytest.mark.parametrize("modality", MODALITIES)
@pytest.mark.parametrize("grammar, edits", [(True, None), (True, False), (False, None)])
def test_layers_as_computed_group_by_group(model, modality, grammar, edits):
    rng = np.random.default_rng(4242)
    for observations in corpus_utterances(model, modality, rng, 12 if edits is None and grammar else 4):
        decoder = D.PrefixDecoder(model, modality, grammar=grammar, edits=edits)
        for observation in observations:
            decoder.push(observation)
        assert_same_layers(decoder._lattice, emissions(model, modality, observations))


def test_soft_evidence_that_leaves_layers_unreachable(model):
    """EXECUTE first has no consistent reading: the layers it alone would reach carry nothing, and
    the later ones sum only their reachable sources (reading it twice, or a miss around it)."""
    states = model.states
    observations = [D.Observation("EXECUTE", {"EXECUTE": 1.0}), D.Observation("FORWARD"), D.Observation("3"),
                    D.Observation("UP", {"UP": 0.5, states[0]: 0.5}), D.Observation("EXECUTE")]
    decoder = D.PrefixDecoder(model, "keyboard")
    for observation in observations:
        decoder.push(observation)
    lattice = decoder._lattice
    assert np.isinf(lattice.log_scale[: lattice.layers]).any()  # the case this test is about
    assert_same_layers(lattice, emissions(model, "keyboard", observations))


@pytest.mark.parametrize("modality", MODALITIES)
def test_pops_pushes_and_growth(model, modality):
    """Past the tables' first room (they grow), and a layer computed again after a pop."""
    channel = model.modality(modality)
    rng = np.random.default_rng(7)
    programs = [p for p in read_corpus() if all(channel.observable(t) for t in p)]
    long = [D.Observation(t) for program in programs[:6] for t in program[:-1]][: model.language.max_program_tokens - 1]
    assert len(long) > D.PREFIX_ROOM
    decoder = D.PrefixDecoder(model, modality)
    kept = []
    for observation in long:
        other = D.Observation(channel.symbols[int(rng.integers(len(channel.symbols)))])
        if channel.observable(other.token):
            decoder.push(other)
            decoder.pop()
        decoder.push(observation)
        kept.append(observation)
    assert_same_layers(decoder._lattice, emissions(model, modality, kept))
