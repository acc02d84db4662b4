"""The k-best search and the alignment DP at EXECUTE give, bit for bit, what the straightforward
versions kept here give: Huang and Chiang's algorithm 3 with one heap of every candidate, the
alignment forward pass over (program, c, j) tables and each path's prior summed alone. Lattices of
corpus programs, clean and noised, in every modality; random programs and channels for the DP."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

from services.dialog import decoder as D
from services.dialog.corpus import read_corpus
from services.dialog.hmm import load_model
from services.dialog.modalities import sample_observations

PATHS = 150


class ReferenceKBest:
    """Algorithm 3 as first written: every candidate a heap tuple (-score, predecessor, rank, weight)."""

    def __init__(self, lattice):
        self.lattice = lattice
        self.best_flat = lattice.best.reshape(-1)
        self.back_flat = lattice.back.reshape(-1)
        self.derivations, self.candidates = {}, {}

    def incoming(self, node):
        lat = self.lattice
        if node == D._FINAL:
            nodes = np.concatenate([f * lat.P + np.flatnonzero(lat.final) for f in lat.final_layers()])
            return nodes, np.zeros(len(nodes))
        layer, p = divmod(node, lat.P)
        nodes = [src * lat.P + np.arange(lat.P) for src, _ in lat.groups[layer]]
        weights = [lat.log_trans[:, p] + add[p] for _, add in lat.groups[layer]]
        return np.concatenate(nodes), np.concatenate(weights)

    def first(self, node):
        if node == D._FINAL:
            nodes, _ = self.incoming(node)
            scores = self.best_flat[nodes]
            best = int(np.argmax(scores))
            return float(scores[best]), int(nodes[best]), 0, 0.0
        score, predecessor = float(self.best_flat[node]), int(self.back_flat[node])
        return score, predecessor, 0, score - float(self.best_flat[predecessor])

    def kth(self, node, k):
        if node == D._SOURCE:
            return (0.0, D._SOURCE, 0, 0.0) if k == 0 else None
        found = self.derivations.get(node)
        if found is None:
            found = self.derivations[node] = [self.first(node)]
            if found[0][0] == -math.inf:
                found.clear()
        while len(found) <= k:
            if not found:
                return None
            heap = self.candidates.get(node)
            if heap is None:
                nodes, weights = self.incoming(node)
                scores = self.best_flat[nodes] + weights
                keep = np.isfinite(scores) & (nodes != found[0][1])
                heap = [(-s, u, 0, w) for s, u, w in zip(scores[keep].tolist(), nodes[keep].tolist(), weights[keep].tolist())]
                heapq.heapify(heap)
                self.candidates[node] = heap
            _, predecessor, rank, weight = found[-1]
            following = self.kth(predecessor, rank + 1)
            if following is not None:
                heapq.heappush(heap, (-(following[0] + weight), predecessor, rank + 1, weight))
            if not heap:
                return None
            negative, predecessor, rank, weight = heapq.heappop(heap)
            found.append((-negative, predecessor, rank, weight))
        return found[k]

    def path(self, k):
        top = self.kth(D._FINAL, k)
        if top is None:
            return None
        states, (_, node, rank, _) = [], top
        while node != D._SOURCE:
            states.append(node % self.lattice.P)
            _, node, rank, _ = self.derivations[node][rank] if rank else self.first(node)
        return float(top[0]), states[::-1]


def reference_alignment_terms(programs, emission, channel):
    """The alignment DP over (program, c, j) tables, one step per intended token."""
    n = emission.shape[0]
    lengths = np.array([len(p) for p in programs])
    ids = np.zeros((len(programs), int(lengths.max())), dtype=np.int64)
    for row, program in enumerate(programs):
        ids[row, : len(program)] = program
    column_max = emission.max(axis=1)
    normalised = (emission / column_max[:, None]).T
    with np.errstate(divide="ignore"):
        read = D._with_log(normalised, np.log(normalised) + np.log(column_max))
    once = [D._with_log(math.exp(w), w) for w in channel.log_read_once]
    duplicates = channel.duplicates and n >= 2
    if duplicates:
        twice = D._with_log(math.exp(channel.log_read_twice), channel.log_read_twice) * read[:, :-1] * read[:, 1:]
    m, missed = channel.max_missed, D._with_log(math.exp(channel.log_missed), channel.log_missed)
    mass = np.zeros((len(programs), m + 1, n + 1), dtype=complex)
    mass[:, 0, 0] = 1.0
    log_scale = np.zeros(len(programs))
    out_mass, out_scale = np.zeros(len(programs), dtype=complex), np.zeros(len(programs))
    for i in range(ids.shape[1]):
        new = np.zeros_like(mass)
        token = ids[:, i]
        new[:, 0, 1:] = read[token] * sum(once[c] * mass[:, c, :-1] for c in range(m + 1))
        if duplicates:
            new[:, 0, 2:] += twice[token] * mass[:, :, :-2].sum(axis=1)
        if m:
            new[:, 1:] = missed * mass[:, :-1]
        exponent = np.maximum(np.frexp(new.real.max(axis=(1, 2)))[1], -1000)
        mass = new * np.ldexp(1.0, -exponent)[:, None, None]
        log_scale += exponent * math.log(2.0)
        ending = lengths == i + 1
        out_mass[ending] = mass[ending, :, n].sum(axis=1)
        out_scale[ending] = log_scale[ending]
    total, mean_log = out_mass.real, out_mass.imag / D._EXPECTATION_STEP
    with np.errstate(divide="ignore", invalid="ignore"):
        log_likelihood = np.where(total > 0, np.log(total) + out_scale + np.log(column_max).sum(), -np.inf)
        entropy = np.where(total > 0, log_likelihood - mean_log / total, 0.0)
    return log_likelihood, np.maximum(entropy, 0.0)


@pytest.fixture(scope="module")
def model():
    return load_model()


def lattices(model, modality, count=5, seed=4242):
    """Lattices of corpus programs the modality can express, clean and noised by its channel."""
    rng = np.random.default_rng(seed)
    channel = model.modality(modality)
    programs = [p for p in read_corpus() if all(channel.observable(t) for t in p)]
    for program in programs[:: max(1, len(programs) // count)][:count]:
        noised = [t for t in sample_observations(channel, program, rng) if channel.observable(t)] or list(program)
        for tokens in (program, noised):
            decoder = D.PrefixDecoder(model, modality, 64)
            for token in tokens:
                decoder.push(D.Observation(token))
            yield decoder._lattice, decoder.emission[: len(tokens)]


@pytest.mark.parametrize("modality", ["keyboard", "gesture", "fiducial"])
def test_the_k_best_paths_are_the_reference_ones_in_order(model, modality):
    for lattice, _ in lattices(model, modality):
        fast, reference = D._LazyKBest(lattice), ReferenceKBest(lattice)
        got = [fast.path(r) for r in range(PATHS)]
        want = [reference.path(r) for r in range(PATHS)]
        assert got == want  # scores bit for bit, states and order (ties included)
        assert any(path is not None for path in got)


def test_the_search_ends_where_the_reference_does():
    """A lattice with few paths: both run out at the same rank."""
    model = load_model()
    decoder = D.PrefixDecoder(model, "fiducial", 4, edits=False)
    for token in ("STOP", "EXECUTE"):
        decoder.push(D.Observation(token))
    fast, reference = D._LazyKBest(decoder._lattice), ReferenceKBest(decoder._lattice)
    got = [fast.path(r) for r in range(400)]
    assert got == [reference.path(r) for r in range(400)]
    assert got[-1] is None and got[0] is not None


@pytest.mark.parametrize("miss, duplicate, max_missed", [(0.05, 0.04, 1), (0.05, 0.0, 1), (0.0, 0.04, 0),
                                                        (0.1, 0.1, 2), (0.02, 0.03, 3), (0.0, 0.0, 0)])
def test_the_alignment_terms_are_the_reference_ones_whatever_the_batch(model, miss, duplicate, max_missed):
    rng = np.random.default_rng(17 + max_missed)
    channel = D._ReadChannel.of(miss, duplicate, max_missed)
    states = len(model.states)
    for observations in (1, 2, 5, 14, 41):
        emission = rng.dirichlet(np.full(states, 0.3), size=observations)
        emission[rng.random(emission.shape) < 0.2] = 0.0  # impossible readings too
        emission[np.arange(observations), rng.integers(states, size=observations)] += 0.1
        programs = [list(rng.integers(states, size=int(rng.integers(1, observations + 4)))) for _ in range(12)]
        got = D._alignment_terms(programs, emission, channel)
        batched = reference_alignment_terms(programs, emission, channel)
        alone = [reference_alignment_terms([p], emission, channel) for p in programs]
        for want in (batched, tuple(np.concatenate(parts) for parts in zip(*alone))):
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_path_priors_are_each_path_summed_alone(model):
    rng = np.random.default_rng(5)
    for lattice, _ in lattices(model, "keyboard", count=2):
        search = D._LazyKBest(lattice)
        paths = [found[1] for found in (search.path(r) for r in range(60)) if found is not None]
        paths += [list(rng.integers(1, lattice.P, size=int(rng.integers(1, 30)))) for _ in range(20)]
        want = [lattice.log_trans[[D._SOURCE, *path[:-1]], path].sum() for path in paths]
        assert np.array_equal(D._path_log_priors(lattice.log_trans, paths), np.array(want))


def random_program(model, channel, rng, length):
    """A consistent program of `length` tokens the modality can show, each token drawn uniformly
    among those the grammar allows next: unlike the corpus's, the prior does not favour it, so the
    search takes many rounds."""
    automaton = D.grammar_automaton(model.language, model.states)
    execute = model.states.index(model.language.execute)
    showable = [i for i, t in enumerate(model.states) if channel.observable(t) and i != execute]
    while True:
        state, tokens = automaton.start, []
        while len(tokens) < length - 1:
            allowed = [t for t in showable if automaton.delta[state, t] >= 0]
            if not allowed:
                break
            token = allowed[int(rng.integers(len(allowed)))]
            state = int(automaton.delta[state, token])
            tokens.append(token)
        if len(tokens) == length - 1 and automaton.delta[state, execute] >= 0:
            return tuple(model.states[t] for t in (*tokens, execute))


def flat(decoding):
    return (tuple((c.tokens, c.log_joint, c.posterior) for c in decoding.candidates), decoding.covered_mass,
            decoding.entropy, decoding.entropy_lower, decoding.entropy_derivations, decoding.log_evidence,
            decoding.exact_top_k, decoding.certified)


@pytest.mark.parametrize("modality", ["keyboard", "gesture", "fiducial"])
def test_totals_computed_ahead_change_nothing(model, modality, monkeypatch):
    """Enumerating ahead and computing the totals of several rounds in one pass gives the decoding
    that computing them round by round gives (the alignment DP's results do not depend on the batch)."""
    rng = np.random.default_rng(77)
    channel = model.modality(modality)
    corpus = [p for p in read_corpus() if all(channel.observable(t) for t in p)]
    for program in corpus[:4] + [random_program(model, channel, rng, length) for length in (8, 14, 14, 20)]:
        noised = [t for t in sample_observations(channel, program, rng) if channel.observable(t)] or list(program)
        for tokens in (program, noised):
            observations = [D.Observation(t) for t in tokens]
            decodings = []
            for speculate_from, speculation in ((10**9, 2), (0, 2), (1, 2), (2, 2), (1, 10**6)):
                monkeypatch.setattr(D, "SPECULATE_FROM_ROUND", speculate_from)
                monkeypatch.setattr(D, "SPECULATION", speculation)
                decodings.append([flat(D.decode(model, observations, modality, k, target_mass=mass))
                                  for k, mass in ((64, 0.99), (16, None), (5, 0.5))])
            assert all(decoding == decodings[0] for decoding in decodings[1:])
