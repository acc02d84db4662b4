"""Consistent decoding: the K best programs and their exact posterior P(S | O).

The search space is the product of the HMM with the grammar's finite automaton, unrolled over the
observations into a lattice (a DAG). Its nodes are (observations consumed j, intended tokens missed
since the last read c, product state p = (hidden token, automaton state)); its edges are one
intended token each, read once, read twice (a duplicate) or missed, with the sampler's law
(modalities.sample_observations): a proper distribution over read patterns. Then

- Viterbi over the lattice gives each node's best derivation, and the lazy k-best algorithm
  (Huang and Chiang 2005, algorithm 3; on a graph it is Jimenez and Marzal's recursive enumeration)
  extends a node's list of derivations only when a successor asks for it;
- a forward pass over the same lattice sums every derivation of every consistent program: the
  normaliser P(O), so each candidate's posterior is exact rather than renormalised over the K; the
  same pass carries the expectation semiring, which gives the entropy over derivations;
- with edits, a program has several derivations (alignments). Derivations are enumerated best
  first and each new program's total (all its alignments, by a batched DP that also gives the
  alignments' entropy H(A | S, O)) is exact; the programs not seen share the rest of P(O), so the
  listed ones are certified the true top programs once that rest is below the last one's total.
  H(S | O) = H(S, A | O) - sum_S P(S | O) H(A | S, O) is then exact up to the unseen programs'
  share, which is bounded (entropy, entropy_lower).
- K is a cap; with target_mass the fewest best programs covering that much posterior are listed.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from services.dialog.hmm import DialogModel
from services.dialog.modalities import ModalityModel
from shared.contract.language import ArgumentRule, Language

DEFAULT_K = 64
# With edits several derivations share one program. Compute budgets of the search, not statistical
# parameters (a derivation costs ~0.1 ms at 40 tokens): finding the programs to list stops after this
# many derivations per candidate wanted, and proving them the top ones may at most multiply the
# derivations that finding took by CERTIFICATION_WORK, or take CERTIFICATION_FLOOR derivations when
# that is more (a few ms at 40 tokens). When a budget ends the search first, the decoding says so
# (exact_top_k, certified).
DERIVATIONS_PER_CANDIDATE = 16
CERTIFICATION_WORK = 2
CERTIFICATION_FLOOR = 64
# Derivations enumerated before the first check when a target mass may be reached early, and the
# growth of the batches after it: each check runs the alignment DP once over the new programs.
# (Work only: neither changes which programs are listed or certified, only how many checks it takes.)
FIRST_BATCH = 8
BATCH_GROWTH = 8
# From this round on (0 is the first), while the list is not found, the derivations the next rounds
# of the finding may take are enumerated with this one, up to SPECULATION times this round's own,
# and their programs' totals computed in one pass (the rounds after the second each bring a few
# programs, and a pass costs about the same for one program as for sixty). What is enumerated ahead
# is wasted when the target mass is reached first: the bound keeps that below the round's own work
# once more. The first round is not: a clear utterance stops after it. (Work only: the rounds and
# their checks are those of the search without it; measured: from round 1 is 3-10% faster than from
# round 2 on random and corpus programs, and the bound costs nothing measurable.)
SPECULATE_FROM_ROUND = 1
SPECULATION = 2

_SOURCE = 0  # node id of the start state in layer (0, 0)
_FINAL = -2


@dataclass(frozen=True)
class Observation:
    """One perceived token; `likelihood` (soft evidence over intended tokens) replaces B when present."""

    token: str
    likelihood: Mapping[str, float] | None = None
    p_insertion: float | None = None  # the perceiver's P(this token duplicates the one before), if estimated
    p_missed: float | None = None  # the perceiver's P(a token is missing beside this one), if estimated


# The perceiver's edit probabilities are floored so that no edit is ruled out (as the likelihoods are).
_PERCEIVED_EDIT_FLOOR = 1e-3


def edit_rates(channel: ModalityModel, observations: Sequence[Observation]) -> tuple[float, float]:
    """(miss, duplicate) for the read channel: the perceiver's own estimates when every observation
    carries them (their mean over the utterance: the lattice has one rate per utterance), else the
    modality's fixed rates."""
    if observations and all(o.p_missed is not None and o.p_insertion is not None for o in observations):
        miss = max(_PERCEIVED_EDIT_FLOOR, sum(o.p_missed for o in observations) / len(observations))  # type: ignore[misc]
        duplicate = max(_PERCEIVED_EDIT_FLOOR, sum(o.p_insertion for o in observations) / len(observations))  # type: ignore[misc]
        scale = min(1.0, 0.99 / (miss + duplicate))  # the two and reading once share one token's mass
        return miss * scale, duplicate * scale
    return channel.miss, channel.duplicate


@dataclass(frozen=True)
class Candidate:
    tokens: tuple[str, ...]  # EXECUTE included
    log_joint: float  # log P(S, O), every alignment summed
    posterior: float  # P(S | O), exact: divided by P(O) over all consistent programs


@dataclass(frozen=True)
class Decoding:
    observed: tuple[str, ...]
    modality: str
    candidates: tuple[Candidate, ...]  # by posterior, descending
    covered_mass: float  # sum of the candidates' posteriors
    entropy: float  # nats: H(S | O) over programs; with edits an upper bound, entropy_lower below it
    log_evidence: float  # log P(O) summed over every consistent program
    entropy_scope: str = "programs"  # what the entropy is over: programs (alignments summed out)
    # The candidates are the true best programs of the whole posterior; False when the search's work
    # cap stopped it before it could prove that (they are then the best of those it found).
    exact_top_k: bool = True
    entropy_lower: float | None = None  # a lower bound on H(S | O); None: entropy is exact
    entropy_derivations: float | None = None  # H(S, alignment | O), exact; None: no edits (= entropy)
    certified: int | None = None  # the first this many candidates are provably the best, in order; None: all

    def __post_init__(self) -> None:
        if self.certified is None:
            object.__setattr__(self, "certified", len(self.candidates))
        if self.entropy_lower is None:
            object.__setattr__(self, "entropy_lower", self.entropy)
        if self.entropy_derivations is None:
            object.__setattr__(self, "entropy_derivations", self.entropy)


# ---------------------------------------------------------------------------------------------
# The grammar as a deterministic finite automaton over the program tokens


@dataclass(frozen=True, eq=False)
class Automaton:
    labels: tuple[str, ...]
    start: int
    accepting: frozenset[int]
    delta: np.ndarray  # (automaton states, tokens) -> next state, -1 where the token is illegal

    def accepts(self, token_ids: Sequence[int]) -> bool:
        state = self.start
        for token in token_ids:
            state = int(self.delta[state, token])
            if state < 0:
                return False
        return state in self.accepting


def grammar_automaton(language: Language, tokens: Sequence[str]) -> Automaton:
    """The language's syntax and semantics as a DFA: argument phase x the required commands seen so far.

    Phases: start (no command yet), ready (an instruction is complete), need (a required argument
    is due), optional (an optional argument may follow), done (after EXECUTE, nothing may follow)."""
    tracked = frozenset(t for spec in language.commands.values() for t in spec.requires_earlier)

    def step(state: tuple[str, frozenset[str]], token: str) -> tuple[str, frozenset[str]] | None:
        phase, seen = state
        if phase == "done":
            return None
        if token == language.execute:
            return ("done", seen) if phase in ("ready", "optional") else None
        if token in language.numbers:
            return ("ready", seen) if phase in ("need", "optional") else None
        spec = language.commands.get(token)
        if spec is None or phase == "need" or not set(spec.requires_earlier) <= seen:
            return None
        following = {ArgumentRule.NONE: "ready", ArgumentRule.REQUIRED: "need", ArgumentRule.OPTIONAL: "optional"}
        return following[spec.argument], seen | ({token} & tracked)

    start = ("start", frozenset())
    index = {start: 0}
    order = [start]
    rows: list[list[int]] = []
    for state in order:  # grows while new states are found
        row = []
        for token in tokens:
            following = step(state, token)
            if following is None:
                row.append(-1)
                continue
            if following not in index:
                index[following] = len(order)
                order.append(following)
            row.append(index[following])
        rows.append(row)
    labels = tuple(f"{phase}{'+' + ','.join(sorted(seen)) if seen else ''}" for phase, seen in order)
    accepting = frozenset(i for i, (phase, _) in enumerate(order) if phase == "done")
    return Automaton(labels, 0, accepting, np.array(rows, dtype=np.int64))


def free_automaton(tokens: Sequence[str]) -> Automaton:
    """One accepting state that takes every token: decoding with the grammar switched off."""
    return Automaton(("any",), 0, frozenset({0}), np.zeros((1, len(tokens)), dtype=np.int64))


@dataclass(frozen=True, eq=False)
class _Product:
    """HMM x automaton. Product state 0 is the start (before any token); the rest are (token, state)."""

    token_of: np.ndarray  # model-state index of each product state; -1 for the start
    final: np.ndarray  # bool: the automaton accepts after this product state
    trans: np.ndarray  # (P, P): Pi out of the start, A between tokens, 0 where the automaton forbids


@lru_cache(maxsize=32)
def _product(model: DialogModel, grammar: bool) -> _Product:
    tokens = model.states
    automaton = grammar_automaton(model.language, tokens) if grammar else free_automaton(tokens)
    reached = automaton.delta[automaton.delta >= 0].tolist()
    tokens_into = np.nonzero(automaton.delta >= 0)[1].tolist()
    pairs = sorted(set(zip(tokens_into, reached)))  # (token, automaton state after it)
    token_of = np.array([-1] + [t for t, _ in pairs], dtype=np.int64)
    target_state = np.array([automaton.start] + [q for _, q in pairs], dtype=np.int64)
    final = np.array([False] + [q in automaton.accepting for _, q in pairs])
    # The automaton state a product state is in is target_state; moving to (t', q') needs delta[q, t'] == q'.
    n = len(token_of)
    allowed = np.zeros((n, n), dtype=bool)
    allowed[:, 1:] = automaton.delta[target_state][:, token_of[1:]] == target_state[None, 1:]
    trans = np.zeros((n, n))
    trans[0, 1:] = model.startprob[token_of[1:]]
    trans[1:, 1:] = model.transmat[np.ix_(token_of[1:], token_of[1:])]
    trans *= allowed
    return _Product(token_of, final, trans)


# ---------------------------------------------------------------------------------------------
# The lattice


def _emission_row(model: DialogModel, modality: ModalityModel, observation: Observation, j: int) -> np.ndarray:
    """The emission term of each hidden token for observation j (B's column, or the soft evidence)."""
    if observation.likelihood is not None:
        row = np.zeros(len(model.states))
        for token, value in observation.likelihood.items():
            if not model.language.is_token(token):
                raise ValueError(f"observation {j}: likelihood names {token!r}, not a token of the language")
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"observation {j}: likelihood of {token} must be finite and >= 0, got {value!r}")
            if token in model.states:
                row[model.states.index(token)] = value
        if not row.any():
            raise ValueError(f"observation {j}: the likelihood gives every program token zero weight")
        return row
    if modality.observable(observation.token):
        return modality.emission[:, modality.symbols.index(observation.token)]
    raise ValueError(f"observation {j}: {observation.token!r} is not observable in the {modality.name} modality")


def _emission_terms(model: DialogModel, modality: ModalityModel, observations: Sequence[Observation]) -> np.ndarray:
    """E[j, s]: the emission term of hidden token s for observation j."""
    terms = np.empty((len(observations), len(model.states)))
    for j, observation in enumerate(observations):
        terms[j] = _emission_row(model, modality, observation, j)
    return terms


@dataclass(frozen=True)
class _ReadChannel:
    """How many times each intended token is read, as log weights; the same law as the sampler's
    (modalities.sample_observations), so that it is a proper distribution over read patterns.

    A token is missed with `miss` while fewer than max_missed tokens were missed since the last
    read; once max_missed were, a miss is not allowed and its mass goes to reading once."""

    max_missed: int
    log_missed: float
    log_read_once: tuple[float, ...]  # indexed by c, the tokens missed since the last read
    log_read_twice: float

    @classmethod
    def of(cls, miss: float, duplicate: float, max_missed: int) -> "_ReadChannel":
        max_missed = max_missed if miss > 0 else 0
        once = tuple(math.log(1.0 - duplicate - (miss if c < max_missed else 0.0)) for c in range(max_missed + 1))
        return cls(max_missed, math.log(miss) if miss > 0 else -math.inf, once,
                   math.log(duplicate) if duplicate > 0 else -math.inf)

    @property
    def duplicates(self) -> bool:
        return self.log_read_twice > -math.inf


@lru_cache(maxsize=32)
def _product_logs(product: _Product) -> tuple[np.ndarray, np.ndarray]:
    """(log trans, trans log trans) of a product: the same for every utterance, computed once."""
    with np.errstate(divide="ignore"):
        log_trans = np.log(product.trans)
        trans_log_trans = np.where(product.trans > 0, product.trans * np.where(product.trans > 0, log_trans, 0.0), 0.0)
    return log_trans, trans_log_trans


@lru_cache(maxsize=64)
def _log_trans_into(product: _Product, groups: int = 1) -> np.ndarray:
    """log_trans transposed and repeated for `groups` edge groups: [p, g * P + q] is the log weight of
    q -> p (a Viterbi layer's rows, one contiguous operand for every group)."""
    return np.tile(_product_logs(product)[0].T, (1, groups))


@lru_cache(maxsize=32)
def _entering(product: _Product) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """For each product state p: the states q that may precede it (A or Pi nonzero), ascending, and
    log_trans[q, p] for them. The k-best search's candidates come only from these."""
    log_trans, _ = _product_logs(product)
    preceding = tuple(np.flatnonzero(product.trans[:, p] > 0) for p in range(len(product.token_of)))
    return preceding, tuple(log_trans[q, p] for p, q in enumerate(preceding))


class _Edges(NamedTuple):
    """The incoming edge groups of one layer, stacked: group g comes from layer sources[g] and adds
    adds[g][p] (its log weight) into target state p; weights = exp(adds), kept = weights > 0 and
    zeroed = adds where kept, else 0 (the forward pass's terms). `constant`: the one group's add
    when it is the same for every state (a miss), else None."""

    sources: np.ndarray
    adds: np.ndarray
    weights: np.ndarray
    kept: np.ndarray
    zeroed: np.ndarray
    constant: float | None = None


class _Lattice:
    """The unrolled product for one utterance: layers (j, c), product states p, node id = layer * P + p.

    Layer (j, c) needs only observations before j, so the lattice grows one observation at a time
    (`extend`): its Viterbi and forward columns are final as soon as they are computed. The tables
    are preallocated for `capacity` observations.

    A layer is the source of up to three later ones (missed, read once, read twice): what it carries
    through the transitions (alpha @ trans and its moment) is computed once, when a layer first needs
    it, with the products each use computed before; a layer's edge groups are stacked (_Edges) so
    that its Viterbi and forward steps are a few array operations over all of them."""

    def __init__(self, product: _Product, emission: np.ndarray | None, channel: _ReadChannel, capacity: int | None = None):
        rows = 0 if emission is None else emission.shape[0]
        capacity = max(rows, capacity or rows, 1)
        self.channel = channel
        self.max_missed = channel.max_missed
        self.product = product
        self.token_of, self.final, self.trans = product.token_of, product.final, product.trans
        self.log_trans, self.trans_log_trans = _product_logs(product)
        self.P = len(self.token_of)
        self.capacity = capacity
        self._allocate(capacity)
        self.best[0, 0], self.alpha[0, 0], self.log_scale[0] = 0.0, 1.0, 0.0
        self.groups: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._set_edge_constants()
        self._states = np.arange(self.P)
        self.n = 0
        self._compute_layers()  # (0, c): tokens missed before the first observation
        for row in (emission if emission is not None else ()):
            self.extend(row)

    def _allocate(self, observations: int) -> None:
        layers, P = (observations + 1) * (self.max_missed + 1), self.P
        self.log_e = np.empty((observations, P))
        self.best = np.full((layers, P), -np.inf)
        self.back = np.full((layers, P), _SOURCE, dtype=np.int64)
        self.alpha = np.zeros((layers, P))  # normalised per layer; true = alpha * exp(log_scale)
        self.mean_log = np.zeros((layers, P))  # E[log weight of the prefix | it ends here]
        self.log_scale = np.full(layers, -np.inf)
        # alpha @ trans and (alpha * mean_log) @ trans + alpha @ trans_log_trans, once a layer is a source
        self.carried = np.empty((layers, P))
        self.carried_moment = np.empty((layers, P))
        self.is_carried = np.zeros(layers, dtype=bool)

    def _set_edge_constants(self) -> None:
        """What every layer's edges share: the missed edge's terms, the read-once log weights and
        where a layer's sources are relative to it (per c_from: read once, then read twice)."""
        channel, width = self.channel, self.max_missed + 1
        missed = np.full((1, self.P), channel.log_missed)
        weight = np.exp(missed)
        self._missed = (missed, weight, weight > 0, np.where(weight > 0, missed, 0.0), channel.log_missed)
        self._log_read_once = np.array(channel.log_read_once)[:, None]
        self._once_offsets = np.arange(width) - width
        self._both_offsets = np.stack([self._once_offsets, self._once_offsets - width], axis=1).reshape(-1)

    @property
    def layers(self) -> int:
        return (self.n + 1) * (self.max_missed + 1)

    def _grow(self) -> None:
        """Twice the room: the tables are copied once per doubling, not once per observation."""
        names = ("log_e", "best", "back", "alpha", "mean_log", "log_scale", "carried", "carried_moment", "is_carried")
        old = {name: getattr(self, name) for name in names}
        self._allocate(2 * self.capacity)
        for name, table in old.items():
            getattr(self, name)[: len(table)] = table
        self.capacity *= 2

    def extend(self, emission_row: np.ndarray) -> None:
        """Take the next observation's emission terms and compute the layers they complete."""
        if self.n >= self.capacity:
            self._grow()
        e = np.zeros(self.P)
        e[1:] = emission_row[self.token_of[1:]]
        with np.errstate(divide="ignore"):
            self.log_e[self.n] = np.log(e)
        self.n += 1
        self._compute_layers()

    def _compute_layers(self) -> None:
        for c in range(0 if self.n else 1, self.max_missed + 1):
            target = self.layer(self.n, c)
            edges = self._edges(self.n, c)
            self.groups[target] = list(zip(edges.sources.tolist(), edges.adds))
            self.is_carried[target] = False  # a layer computed again after truncate
            self._viterbi_layer(target, edges)
            self._forward_layer(target, edges)

    def truncate(self, n: int) -> None:
        """Forget the observations from n on (their layers are computed again when extended)."""
        self.n = min(self.n, n)

    def layer(self, j: int, c: int) -> int:
        return j * (self.max_missed + 1) + c

    def _edges(self, j: int, c: int) -> _Edges:
        """Incoming edge groups of layer (j, c): a miss from (j, c - 1); or for c = 0, per c_from,
        reading observation j - 1 once from (j - 1, c_from) and, with duplicates, j - 2 and j - 1 as
        one token read twice from (j - 2, c_from)."""
        if c > 0:
            return _Edges(np.array([self.layer(j, c - 1)]), *self._missed)
        once = self._log_read_once + self.log_e[j - 1]
        if j >= 2 and self.channel.duplicates:
            adds = np.empty((self.max_missed + 1, 2, self.P))
            adds[:, 0] = once
            adds[:, 1] = self.channel.log_read_twice + self.log_e[j - 2] + self.log_e[j - 1]
            adds, offsets = adds.reshape(-1, self.P), self._both_offsets
        else:
            adds, offsets = once, self._once_offsets
        weights = np.exp(adds)
        kept = weights > 0
        return _Edges(self.layer(j, 0) + offsets, adds, weights, kept, np.where(kept, adds, 0.0))

    def final_layers(self) -> list[int]:
        return [self.layer(self.n, c) for c in range(self.max_missed + 1)]

    def viterbi(self) -> None:
        """Nothing left to do: every layer's Viterbi column is computed when its observation arrives."""

    def _viterbi_layer(self, target: int, edges: _Edges) -> None:
        """best[target][p] = the best of best[src][q] + log_trans[q, p] + add[p] over the groups
        (src, add) and the states q, in that order: the first of equal scores wins (its back pointer)."""
        P, sources = self.P, edges.sources
        if edges.constant is not None:  # one group, the same add into every state
            scores = _log_trans_into(self.product) + self.best[sources[0]]
            scores += edges.constant
            row = scores.argmax(axis=1)
            self.best[target] = scores[self._states, row]
            self.back[target] = sources[0] * P + row
            return
        # scores[p, group * P + q], each summed in the order (best + log_trans) + add
        groups = len(sources)
        scores = _log_trans_into(self.product, groups) + self.best[sources].reshape(1, groups * P)
        by_group = scores.reshape(P, groups, P)
        by_group += edges.adds.T[:, :, None]
        row = scores.argmax(axis=1)
        self.best[target] = scores[self._states, row]
        group, state = np.divmod(row, P)
        self.back[target] = sources[group] * P + state

    # -- forward with the expectation semiring -------------------------------------------------

    def _carry(self, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What the source layers carry through the transitions, computed once a layer."""
        for src in sources.tolist():
            if not self.is_carried[src]:
                alpha, mean_log = self.alpha[src], self.mean_log[src]
                self.carried[src] = alpha @ self.trans
                self.carried_moment[src] = (alpha * mean_log) @ self.trans + alpha @ self.trans_log_trans
                self.is_carried[src] = True
        return self.carried[sources], self.carried_moment[sources]

    def _forward_layer(self, target: int, edges: _Edges) -> None:
        alpha, mean_log, log_scale = self.alpha, self.mean_log, self.log_scale
        alpha[target], mean_log[target], log_scale[target] = 0.0, 0.0, -np.inf  # a layer computed again after truncate
        scales = log_scale[edges.sources]
        listed = scales.tolist()  # (a few: Python's max and min are quicker than numpy's)
        reference = max(listed)
        if reference == -math.inf:
            return  # no source layer is reachable
        if len(listed) > 1 and min(listed) == -math.inf:  # unreachable source layers add nothing
            live = scales != -np.inf
            edges, scales = _Edges(*(part[live] for part in edges[:5])), scales[live]
        x, y = self._carry(edges.sources)
        if edges.constant is not None and edges.weights[0, 0] > 0:  # one group (its own sum), one weight into every state
            weight = float(edges.weights[0, 0])
            mass, moment = weight * x[0] + 0.0, weight * (y[0] + edges.constant * x[0]) + 0.0
        else:
            masses = edges.weights * x
            moments = np.where(edges.kept, edges.weights * (y + edges.zeroed * x), 0.0)
            if len(scales) > 1:  # scaled to the largest (exp(0) = 1: one group is its own sum)
                factors = np.exp(scales - reference)[:, None]
                masses, moments = factors * masses, factors * moments
            # summed in the groups' order (a reduction over axis 0 adds row after row), from 0 as sum() did
            mass, moment = np.add.reduce(masses, axis=0) + 0.0, np.add.reduce(moments, axis=0) + 0.0
        total = mass.sum()
        if total <= 0:
            return
        np.divide(mass, total, out=alpha[target])
        log_scale[target] = reference + math.log(total)
        np.divide(moment, mass, out=mean_log[target], where=mass > 0)  # 0 (set above) where no mass

    def forward(self) -> tuple[float, float]:
        """(log P(O), E[log weight]) over every derivation of every accepted path (the columns are
        computed as observations arrive; this sums the last one's accepting states)."""
        finals = [(self.log_scale[f], self.alpha[f] * self.final, self.mean_log[f]) for f in self.final_layers() if self.log_scale[f] > -np.inf]
        finals = [(s, a, m) for s, a, m in finals if a.sum() > 0]
        if not finals:
            return -math.inf, 0.0
        reference = max(s for s, _, _ in finals)
        mass = sum(math.exp(s - reference) * a.sum() for s, a, _ in finals)
        moment = sum(math.exp(s - reference) * float(a @ m) for s, a, m in finals)
        return reference + math.log(mass), moment / mass


class _Candidates:
    """A node's candidate derivations not yet taken, in the order of Huang and Chiang's heap (score
    descending, then predecessor node id): the one-edge extensions of the predecessors' best
    derivations, sorted once (none is made a tuple unless it is taken), merged with a heap of the
    later-rank ones pushed as the search goes. A predecessor has one entry at a time (its next
    rank), so (score, predecessor) orders them totally, as the heap of every candidate did. The
    sorted lists end in a +inf sentinel (no candidate left there)."""

    __slots__ = ("heap", "negated", "predecessors", "weights", "next")

    def __init__(self, negated: list[float], predecessors: list[int], weights: list[float]):
        self.heap: list[tuple[float, int, int, float]] = []
        self.negated, self.predecessors, self.weights = negated, predecessors, weights
        self.next = 0


class _LazyKBest:
    """Huang and Chiang's lazy k-best (algorithm 3) over the lattice's DAG.

    derivations[node][r] = (score, predecessor node, predecessor rank, edge log weight); the r-th
    best derivation of a node is computed only when the (r)-th of a successor needs it."""

    def __init__(self, lattice: _Lattice):
        self.lattice = lattice
        self.P = lattice.P
        used = lattice.layers * lattice.P
        # Python floats and ints: the search reads single entries, which lists give without boxing.
        self.best_list = lattice.best.reshape(-1)[:used].tolist()
        self.back_list = lattice.back.reshape(-1)[:used].tolist()
        self.token_of = lattice.token_of.tolist()
        self.derivations: dict[int, list[tuple[float, int, int, float]]] = {}
        self.candidates: dict[int, _Candidates] = {}
        self._layer_sources: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._preceding, self._log_trans_into = _entering(lattice.product)
        self._negated_best = -lattice.best.reshape(-1)[:used]
        self._codes: dict[int, int] = {}  # each derivation's states as one integer, by rank * _node_stride + node
        self._node_stride = used
        self._unit = 1 if lattice.P <= 256 else 2  # bytes a state takes in a code

    def _source_layers(self, layer: int) -> tuple[np.ndarray, np.ndarray]:
        """A layer's source layers' first node ids, ascending, and the log weight each adds (target
        state, source)."""
        cached = self._layer_sources.get(layer)
        if cached is None:
            groups = sorted(self.lattice.groups[layer], key=lambda group: group[0])  # node ids ascending
            cached = self._layer_sources[layer] = (np.array([src * self.P for src, _ in groups]),
                                                   np.array([add for _, add in groups]).T.copy())
        return cached

    def _candidates(self, node: int, first_predecessor: int) -> _Candidates:
        """Every one-edge extension of a predecessor's best derivation but the node's own best one."""
        lat = self.lattice
        if node == _FINAL:
            nodes = np.concatenate([f * lat.P + np.flatnonzero(lat.final) for f in lat.final_layers()])
            weights = np.zeros(len(nodes))
        else:
            layer, p = divmod(node, self.P)
            first_nodes, added = self._source_layers(layer)
            nodes = np.add.outer(first_nodes, self._preceding[p]).ravel()
            # the edge: log_trans[q, p] + add[p] of its group (addition commutes exactly)
            weights = np.add.outer(added[p], self._log_trans_into[p]).ravel()
        # -(best + weight), which rounds as best + weight does (the heap's keys); +inf: unreachable
        negated = self._negated_best[nodes] - weights
        order = np.argsort(negated, kind="stable")  # stable: equal scores by node id, as in the heap
        negated_sorted = negated[order].tolist()
        cut = bisect.bisect_left(negated_sorted, math.inf)
        order = order[:cut]
        predecessors = nodes[order].tolist()
        del negated_sorted[cut + 1:]  # one +inf kept: the sentinel
        weight_list = weights[order].tolist()
        if first_predecessor in predecessors:
            at = predecessors.index(first_predecessor)
            del negated_sorted[at], predecessors[at], weight_list[at]
        if len(negated_sorted) == len(predecessors):  # no +inf was there to keep
            negated_sorted.append(math.inf)
        return _Candidates(negated_sorted, predecessors, weight_list)

    def _first(self, node: int) -> tuple[float, int, int, float]:
        if node == _FINAL:
            lat = self.lattice
            nodes = np.concatenate([f * lat.P + np.flatnonzero(lat.final) for f in lat.final_layers()])
            scores = lat.best.reshape(-1)[nodes]
            best = int(np.argmax(scores))
            return float(scores[best]), int(nodes[best]), 0, 0.0
        score = self.best_list[node]
        predecessor = self.back_list[node]
        return score, predecessor, 0, score - self.best_list[predecessor]

    def kth(self, node: int, k: int) -> tuple[float, int, int, float] | None:
        """The node's k-th best derivation, or None when it has fewer (the source has one)."""
        found = self.derivations.get(node)
        if found is None:
            if node == _SOURCE:
                return (0.0, _SOURCE, 0, 0.0) if k == 0 else None
            first = self._first(node)
            found = self.derivations[node] = [first] if first[0] != -math.inf else []
        if len(found) > k:
            return found[k]
        if not found:
            return None
        queue = self.candidates.get(node)
        if queue is None:
            queue = self.candidates[node] = self._candidates(node, found[0][1])
        heap, negated, predecessors = queue.heap, queue.negated, queue.predecessors
        while len(found) <= k:  # one derivation more each time round
            _, predecessor, rank, weight = found[-1]
            # (the source has no second derivation)
            following = self.kth(predecessor, rank + 1) if predecessor != _SOURCE else None
            if following is not None:
                heapq.heappush(heap, (-(following[0] + weight), predecessor, rank + 1, weight))
            # the better of the heap's top and the next rank-0 candidate, in the heap's order (score, node)
            i = queue.next
            next_negated = negated[i]
            if heap:
                top = heap[0]
                if top[0] < next_negated or (top[0] == next_negated and top[1] < predecessors[i]):
                    heapq.heappop(heap)
                    found.append((-top[0], top[1], top[2], top[3]))
                    continue
            if next_negated == math.inf:
                return None
            queue.next = i + 1
            found.append((-next_negated, predecessors[i], 0, queue.weights[i]))
        return found[k]

    def _code_of(self, node: int, rank: int) -> int:
        """A node's rank-th derivation's product states, first to last, as one integer: a leading 1,
        then a state per byte (or two). Each derivation's is kept, so a path is walked only down to
        the first derivation already seen, and one state more is a shift."""
        memo, chain, stride, bits = self._codes, [], self._node_stride, 8 * self._unit
        code = 1
        while node != _SOURCE:
            key = rank * stride + node
            known = memo.get(key)
            if known is not None:
                code = known
                break
            chain.append((key, node % self.P))
            # Rank-0 predecessors were scored from the Viterbi table, not necessarily stored.
            _, node, rank, _ = self.derivations[node][rank] if rank else self._first(node)
        for key, state in reversed(chain):
            code = memo[key] = (code << bits) | state
        return code

    def derivation(self, k: int) -> tuple[float, int] | None:
        """The k-th best complete derivation: (log weight, its states' code). Two derivations have
        the same code exactly when they are the same program (the automaton is deterministic)."""
        top = self.kth(_FINAL, k)
        if top is None:
            return None
        return top[0], self._code_of(top[1], top[2])

    def states(self, code: int) -> list[int]:
        """The product states a code holds, first to last."""
        units = (code.bit_length() + 8 * self._unit - 1) // (8 * self._unit)
        return np.frombuffer(code.to_bytes(units * self._unit, "big"), dtype=f">u{self._unit}")[1:].tolist()

    def path(self, k: int) -> tuple[float, list[int]] | None:
        """The k-th best complete derivation: (log weight, product states from first to last)."""
        found = self.derivation(k)
        return None if found is None else (found[0], self.states(found[1]))

    def program(self, states: Sequence[int]) -> tuple[int, ...]:
        """The hidden tokens (model-state indices) of a path of product states."""
        return tuple(map(self.token_of.__getitem__, states))


# The expectation semiring as complex numbers: a weight w is carried as w (1 + i h log w). Sums add,
# products multiply like the semiring's pairs (w1 w2, w1 w2 (log w1 + log w2)) scaled by h, with an
# error h^2 (log w)^2 relative, far below float resolution at this h; numpy then does both in one op.
_EXPECTATION_STEP = 1e-20


def _with_log(weight: np.ndarray | float, log_weight: np.ndarray | float) -> np.ndarray:
    """w (1 + i h log w), and 0 where w = 0."""
    weight = np.asarray(weight, dtype=float)
    carried = np.empty(weight.shape, dtype=complex)
    carried.real = weight
    with np.errstate(invalid="ignore"):
        carried.imag = np.where(weight > 0, _EXPECTATION_STEP * weight * log_weight, 0.0)
    return carried


def _alignment_terms(programs: list[list[int]], emission: np.ndarray,
                     channel: _ReadChannel) -> tuple[np.ndarray, np.ndarray]:
    """(log P(O | S), H(A | S, O)) of each program over every alignment A (each intended token read
    once, twice or missed): _Alignments for one batch."""
    return _Alignments(emission, channel).terms(programs)


class _Alignments:
    """The alignment DP of one utterance: a forward pass over (program position, observations read)
    in linear space, rescaled every step, in the expectation semiring (above), so that
    H(A | S, O) = log P(O | S) - E[log weight of an alignment]. The read terms are computed once
    for every batch of programs the search asks about.

    The tables are (missed since the last read c, observations read j, program): the programs on
    the last axis, so each step's products run over contiguous memory. Every product and sum is
    the one the pass would make program by program, in the same order: the results do not depend
    on the batch."""

    def __init__(self, emission: np.ndarray, channel: _ReadChannel):
        self.n, self.m = emission.shape[0], channel.max_missed
        read, self.column_max = _read_terms(emission)
        self.log_column_max = np.log(self.column_max).sum()
        self.once = [_with_log(math.exp(w), w) for w in channel.log_read_once]
        self.missed = _with_log(math.exp(channel.log_missed), channel.log_missed)
        self.duplicates = channel.duplicates and self.n >= 2
        if self.duplicates:  # a token read twice: observations j and j + 1
            self.twice = (_with_log(math.exp(channel.log_read_twice), channel.log_read_twice) * read[:, :-1] * read[:, 1:]).T
        self.read = read.T  # (observation, token)

    def terms(self, programs: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
        """(log P(O | S), H(A | S, O)) of each program, batched."""
        n, m, count = self.n, self.m, len(programs)
        lengths = np.array([len(p) for p in programs])
        ids = np.zeros((int(lengths.max()), count), dtype=np.int64)  # (position, program)
        for row, program in enumerate(programs):
            ids[: len(program), row] = program
        read = self.read[:, ids]  # (observation, position, program): each step's terms gathered once
        twice = self.twice[:, ids] if self.duplicates else None
        mass = np.zeros((m + 1, n + 1, count), dtype=complex)
        mass[0, 0] = 1.0
        new = np.empty_like(mass)
        new[0, 0] = 0.0  # no token is read from no observation; the rest is written every step
        # each step's mass at the last observation and rescaling exponent: a program ending there reads them
        ends = np.empty((len(ids), count, m + 1), dtype=complex)
        exponents = np.empty((len(ids), count), dtype=np.int32)
        for i in range(len(ids)):
            _alignment_step(mass, new, read[:, i], None if twice is None else twice[:, i], self.once, self.missed)
            # rescaled by a power of two, which is exact (at most 2^1000 a step, which cannot overflow)
            # (the real parts' maxima, read off the interleaved real and imaginary parts)
            exponent = exponents[i] = np.maximum(np.frexp(new.view(float).max(axis=(0, 1))[0::2])[1], -1000)
            np.multiply(new, np.ldexp(1.0, -exponent), out=mass)
            ends[i] = mass[:, n].T
        # log_scale summed step after step, as it was rescaled (cumsum adds in that order)
        log_scales = np.cumsum(exponents * math.log(2.0), axis=0)
        last, rows = lengths - 1, np.arange(count)
        out_mass, out_scale = ends[last, rows].sum(axis=1), log_scales[last, rows]
        total, mean_log = out_mass.real, out_mass.imag / _EXPECTATION_STEP
        with np.errstate(divide="ignore", invalid="ignore"):
            log_likelihood = np.where(total > 0, np.log(total) + out_scale + self.log_column_max, -np.inf)
            entropy = np.where(total > 0, log_likelihood - mean_log / total, 0.0)
        return log_likelihood, np.maximum(entropy, 0.0)


def _alignment_step(mass: np.ndarray, new: np.ndarray, read: np.ndarray, twice: np.ndarray | None,
                    once: list[np.ndarray], missed: np.ndarray) -> None:
    """One intended token more: `new` from `mass` (c, j, program), before rescaling."""
    m = len(once) - 1
    gathered = once[0] * mass[0, :-1]
    for c in range(1, m + 1):
        gathered += once[c] * mass[c, :-1]
    np.multiply(read, gathered, out=new[0, 1:])
    if twice is not None:
        pending = np.add(mass[0, :-2], mass[1, :-2]) if m else mass[0, :-2]
        for c in range(2, m + 1):
            pending += mass[c, :-2]
        new[0, 2:] += twice * pending
    if m:
        np.multiply(missed, mass[:-1], out=new[1:])


def _read_terms(emission: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(each token's read term per observation, in the expectation semiring; each observation's
    largest emission term). Every alignment reads each observation once, so each observation's
    column may be divided by its largest entry (added back at the end): the weights stay near 1,
    far from underflow."""
    column_max = emission.max(axis=1)
    normalised = (emission / column_max[:, None]).T  # (token, observation)
    with np.errstate(divide="ignore"):
        return _with_log(normalised, np.log(normalised) + np.log(column_max)), column_max


@lru_cache(maxsize=256)
def _most_alignments(observations: int, channel: _ReadChannel) -> float:
    """The most alignments one program of any length can have with this many observations: its log
    bounds H(A | S, O) for every program, the ones never enumerated included."""
    m = channel.max_missed
    count = np.zeros((m + 1, observations + 1))
    count[0, 0] = 1.0
    most = 0.0
    for _ in range(observations + (observations + 1) * m):  # the longest program the channel can read
        new = np.zeros_like(count)
        new[0, 1:] = count[:, :-1].sum(axis=0)
        if channel.duplicates:
            new[0, 2:] += count[:, :-2].sum(axis=0)
        new[1:, :] = count[:-1, :]
        count = new
        most = max(most, float(count[:, observations].sum()))
    return most


# The forward pass (P(O)) and the alignment DP (each P(S, O)) agree to ~1e-15 of P(O) (brute-force
# tests); the unseen mass P(O) - sum of the seen programs' totals is trusted to this margin, three
# orders of magnitude above that rounding, before it certifies a ranking.
CERTIFY_MARGIN = 1e-12


@dataclass
class _Search:
    """Programs found by enumerating derivations best first, each with its exact posterior."""

    programs: list[tuple[int, ...]]  # by posterior, descending
    log_joints: np.ndarray  # log P(S, O), every alignment summed
    posteriors: np.ndarray  # P(S | O)
    alignment_entropy: np.ndarray  # H(A | S, O); zeros without edits
    listed: int  # the first `listed` programs are the candidates
    certified: int  # the first `certified` are provably the best programs of the whole posterior, in order
    derivations: int

    @property
    def exact(self) -> bool:
        return self.certified >= self.listed


def _listed_count(posteriors: np.ndarray, k: int, target_mass: float | None) -> int:
    """How many of the best programs to list: k, or fewer when they reach target_mass first."""
    count = min(k, len(posteriors))
    if target_mass is not None:
        reached = np.flatnonzero(np.cumsum(posteriors) >= target_mass)
        if reached.size:
            count = min(count, int(reached[0]) + 1)
    return count


def _search(lattice: _Lattice, emission: np.ndarray, log_evidence: float, k: int,
            target_mass: float | None, edits: bool) -> _Search:
    """The top programs: in derivation order without edits (a program is one derivation), else
    certified by the unseen mass (_search_with_edits)."""
    if edits:
        return _search_with_edits(lattice, emission, log_evidence, k, target_mass)
    search = _LazyKBest(lattice)
    programs, joints, covered = [], [], 0.0
    while len(programs) < k and (target_mass is None or covered < target_mass):
        found = search.path(len(programs))
        if found is None:
            break
        programs.append(search.program(found[1]))
        joints.append(found[0])
        covered += math.exp(found[0] - log_evidence)
    count = len(programs)
    return _Search(programs, np.array(joints), np.exp(np.array(joints) - log_evidence), np.zeros(count), count, count, count)


class _Enumeration:
    """Derivations best first, the programs they bring and the programs' exact totals, kept so the
    search can ask for them in any batches: a program's total does not depend on the batch it is
    computed in (_Alignments, _path_log_priors), so totals may be computed ahead, several rounds
    of the search in one pass of the alignment DP."""

    def __init__(self, lattice: _Lattice, emission: np.ndarray):
        self.search, self.alignments = _LazyKBest(lattice), _Alignments(emission, lattice.channel)
        self.log_trans = lattice.log_trans
        self.seen: set[int] = set()  # the programs' codes (_LazyKBest.derivation)
        self.programs: list[tuple[int, ...]] = []  # in the order first seen
        self.paths: list[list[int]] = []  # each program's product states
        self.programs_after = [0]  # programs seen after the first d derivations
        self.exhausted = False
        self.joints, self.entropies = np.zeros(0), np.zeros(0)  # of the first len(joints) programs

    @property
    def derivations(self) -> int:
        return len(self.programs_after) - 1

    def extend(self, derivations: int, programs: int | None = None) -> int:
        """Enumerate until `derivations` derivations (or `programs` programs) are known, or there
        are no more; how many derivations are known."""
        search, seen = self.search, self.seen
        while self.derivations < derivations and not self.exhausted and (programs is None or len(self.programs) < programs):
            found = search.derivation(self.derivations)
            if found is None:
                self.exhausted = True
                break
            if found[1] not in seen:
                seen.add(found[1])
                path = search.states(found[1])
                self.programs.append(search.program(path))
                self.paths.append(path)
            self.programs_after.append(len(self.programs))
        return min(self.derivations, derivations)

    def totals(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(log P(S, O), H(A | S, O)) of the first `count` programs; every program known so far gets
        its totals in the same pass."""
        done = len(self.joints)
        if count > done:
            channel_terms, entropies = self.alignments.terms([list(p) for p in self.programs[done:]])
            priors = _path_log_priors(self.log_trans, self.paths[done:])  # log P(S): Pi and A along the path
            self.joints = np.concatenate([self.joints, priors + channel_terms])
            self.entropies = np.concatenate([self.entropies, entropies])
        return self.joints[:count], self.entropies[:count]


def _path_log_priors(log_trans: np.ndarray, paths: list[list[int]]) -> np.ndarray:
    """log P(S) of each product path: Pi and A along it. Paths of one length are summed as the rows
    of one array, which numpy sums as it sums each path alone (the same pairwise order)."""
    priors = np.empty(len(paths))
    rows_of: dict[int, list[int]] = {}
    for row, path in enumerate(paths):
        rows_of.setdefault(len(path), []).append(row)
    for rows in rows_of.values():
        states = np.array([paths[row] for row in rows])
        previous = np.empty_like(states)
        previous[:, 0], previous[:, 1:] = _SOURCE, states[:, :-1]
        priors[rows] = log_trans[previous, states].sum(axis=1)
    return priors


def _search_with_edits(lattice: _Lattice, emission: np.ndarray, log_evidence: float, k: int,
                       target_mass: float | None) -> _Search:
    """Enumerate derivations best first until the listed programs are provably the top ones.

    Each newly seen program gets its exact total (every alignment). The programs never seen share
    the unseen mass, 1 - the seen programs' posteriors, so none of them can beat a listed one whose
    posterior is above it: that prefix is certified. The search stops when every listed program
    is, or when a budget is spent or cannot suffice (DERIVATIONS_PER_CANDIDATE, CERTIFICATION_WORK)."""
    enumeration = _Enumeration(lattice, emission)
    cap = k * DERIVATIONS_PER_CANDIDATE
    derivations, batch, list_found = 0, FIRST_BATCH if target_mass is not None else k, False
    for round_number in itertools.count():
        seen = enumeration.programs_after[derivations]
        # Until the list is found, a derivation brings at most one new program: never ask for more
        # than the list still lacks.
        wanted = min(batch, cap - derivations) if list_found else min(batch, cap - derivations, k - seen)
        if not list_found and round_number >= SPECULATE_FROM_ROUND:
            # the next rounds' derivations too, for one pass of the alignment DP
            enumeration.extend(min(cap, derivations + SPECULATION * wanted), programs=k)
        got = enumeration.extend(derivations + wanted) - derivations
        derivations += got
        joints, entropies = enumeration.totals(enumeration.programs_after[derivations])
        posteriors = np.exp(joints - log_evidence)
        order = np.argsort(-posteriors, kind="stable")
        listed = _listed_count(posteriors[order], k, target_mass)
        exhausted = got < wanted
        unseen = 0.0 if exhausted else 1.0 - float(posteriors.sum())
        certified = int(np.count_nonzero(posteriors[order[:listed]] >= unseen + CERTIFY_MARGIN))
        enough = listed == k or (target_mass is not None and posteriors[order[:listed]].sum() >= target_mass)
        if enough and not list_found:  # from here on the budget is for certifying the list
            list_found, cap = True, max(CERTIFICATION_WORK * derivations, CERTIFICATION_FLOOR)
        # Certifying needs the unseen mass below the last listed posterior; new programs no larger than
        # that one (they come best first), one per derivation left, could not get it there: stop.
        last = posteriors[order[listed - 1]] if listed else 0.0
        out_of_reach = list_found and unseen - last > last * (cap - derivations)
        if exhausted or (enough and certified == listed) or derivations >= cap or out_of_reach:
            return _Search([enumeration.programs[i] for i in order], joints[order], posteriors[order], entropies[order],
                           listed, listed if exhausted else certified, derivations)
        batch *= BATCH_GROWTH
    raise AssertionError("unreachable")  # itertools.count does not end


def _entropy_bounds(found: _Search, derivation_entropy: float, observations: int, channel: _ReadChannel,
                    edits: bool) -> tuple[float, float]:
    """H(S | O) over programs as (upper, lower) bounds; equal when every program was seen.

    H(S | O) = H(S, A | O) - sum_S P(S | O) H(A | S, O): the first term is exact from the forward pass,
    the sum is exact over the seen programs; the unseen ones (mass u) add between 0 and u times the
    log of the most alignments a program can have. -sum p log p over the seen programs - u log u is
    a lower bound too."""
    if not edits:
        return derivation_entropy, derivation_entropy
    upper = max(0.0, derivation_entropy - float(found.posteriors @ found.alignment_entropy))
    unseen = max(0.0, 1.0 - float(found.posteriors.sum()))
    p = found.posteriors[found.posteriors > 0]
    # each unseen program has posterior at most u, so together they add at least -u log u
    partial = float(-(p * np.log(p)).sum()) - (unseen * math.log(unseen) if unseen > 0 else 0.0)
    spread = unseen * math.log(max(_most_alignments(observations, channel), 1.0)) if unseen > 0 else 0.0
    return upper, min(upper, max(0.0, partial, upper - spread))


# Observations a prefix decoder's tables hold before they double: most programs are shorter (Table I's
# longest is 14 tokens); a longer one costs a copy per doubling.
PREFIX_ROOM = 16


class PrefixDecoder:
    """Decodes an utterance as its observations arrive: each `push` computes the observation's
    emission terms and the lattice layers it completes (Viterbi and forward), so that `decoding()`
    at EXECUTE has only the last layer's sums, the k-best search and the alignment DP left. The
    result is decode()'s on the same observations, bit for bit (decode is this class, fed at once).

    The lattice's edit rates are fixed for an utterance. When every observation carries the
    perceiver's own estimates (edit_rates: their mean), each new one moves the rates: the layers
    are then rebuilt once, at `decoding()`, from the cached emission terms (`rebuilds` counts it)."""

    def __init__(self, model: DialogModel, modality: str, k: int = DEFAULT_K, *, grammar: bool = True,
                 edits: bool | None = None, target_mass: float | None = None):
        if k < 1:
            raise ValueError("k must be at least 1")
        if target_mass is not None and not 0.0 < target_mass <= 1.0:
            raise ValueError(f"target_mass must be in (0, 1], got {target_mass!r}")
        self.model, self.modality, self.k, self.target_mass = model, modality, k, target_mass
        self.channel = model.modality(modality)
        self.use_edits = self.channel.has_edits if edits is None else (edits and self.channel.has_edits)
        self.product = _product(model, grammar)
        self.max_tokens = model.language.max_program_tokens
        self.observations: list[Observation] = []
        self.emission = np.empty((min(PREFIX_ROOM, self.max_tokens), len(model.states)))
        self.rebuilds = 0
        self._lattice: _Lattice | None = None
        self._lattice_rates: tuple[float, float] | None = None

    def _reads(self, rates: tuple[float, float]) -> _ReadChannel:
        return _ReadChannel.of(*rates, self.channel.max_consecutive_missed) if self.use_edits else _ReadChannel.of(0.0, 0.0, 0)

    def push(self, observation: Observation) -> None:
        """Take the next observation; ValueError (nothing changed) for one the model cannot read."""
        j = len(self.observations)
        if j >= self.max_tokens:
            raise ValueError(f"an utterance has at most {self.max_tokens} tokens, got {j + 1}")
        row = _emission_row(self.model, self.channel, observation, j)
        if j >= len(self.emission):
            self.emission = np.concatenate([self.emission, np.empty_like(self.emission)])
        self.emission[j] = row
        self.observations.append(observation)
        rates = edit_rates(self.channel, self.observations)
        if self._lattice is not None and rates == self._lattice_rates:
            self._lattice.extend(self.emission[j])
        elif j == 0:
            self._lattice = _Lattice(self.product, self.emission[:1], self._reads(rates), len(self.emission))
            self._lattice_rates = rates
        else:
            self._lattice = None  # the rates moved: rebuilt when a decoding is asked for

    def __len__(self) -> int:
        return len(self.observations)

    def pop(self) -> None:
        """Take the last observation back (a completion tried and not kept)."""
        self.observations.pop()
        n = len(self.observations)
        if self._lattice is not None:
            rates = edit_rates(self.channel, self.observations)
            if rates != self._lattice_rates or n == 0:
                self._lattice = None
            else:
                self._lattice.truncate(n)

    def decoding_with(self, observation: Observation) -> Decoding:
        """The decoding of the observations so far and one more, which is not kept (what EXECUTE
        now would decode to)."""
        self.push(observation)
        try:
            return self.decoding()
        finally:
            self.pop()

    def decoding(self) -> Decoding:
        """The decoding of the observations so far (the same as decode() on them)."""
        if not self.observations:
            raise ValueError("no observation to decode")
        n = len(self.observations)
        if self._lattice is None:
            rates = edit_rates(self.channel, self.observations)
            self._lattice = _Lattice(self.product, self.emission[:n], self._reads(rates), len(self.emission))
            self._lattice_rates = rates
            self.rebuilds += 1
        return _decoding_of(self._lattice, self.emission[:n], self.observations, self)


def _decoding_of(lattice: _Lattice, emission: np.ndarray, observations: Sequence[Observation], decoder: PrefixDecoder) -> Decoding:
    """What is left at EXECUTE: the last layer's sums, the k-best search and the bounds."""
    model, modality = decoder.model, decoder.modality
    log_evidence, mean_log_weight = lattice.forward()
    observed = tuple(o.token for o in observations)
    if log_evidence == -math.inf:
        return Decoding(observed, modality, (), 0.0, 0.0, -math.inf, "programs", True, 0.0, 0.0)
    derivation_entropy = max(0.0, log_evidence - mean_log_weight)
    found = _search(lattice, emission, log_evidence, decoder.k, decoder.target_mass, decoder.use_edits)
    entropy, entropy_lower = _entropy_bounds(found, derivation_entropy, len(observations), lattice.channel, decoder.use_edits)
    name = model.states.__getitem__
    candidates = tuple(
        Candidate(tuple(map(name, program)), joint, p)
        for program, joint, p in zip(found.programs[: found.listed], found.log_joints.tolist(), found.posteriors.tolist())
    )
    covered = float(sum(c.posterior for c in candidates))
    return Decoding(observed, modality, candidates, covered, float(entropy), float(log_evidence), "programs",
                    bool(found.exact), float(entropy_lower), float(derivation_entropy), int(found.certified))


def decode(model: DialogModel, observations: Sequence[Observation], modality: str, k: int = DEFAULT_K,
           *, grammar: bool = True, edits: bool | None = None, target_mass: float | None = None) -> Decoding:
    """The most likely consistent programs for the observations, each with its exact posterior.

    k: how many programs to list, or with target_mass the cap on them: then the fewest best programs
    whose posteriors sum to target_mass are listed (at most k). The service uses 0.99 (data/dialog.toml):
    the mass a decision over the list may ignore is at most 1%. grammar=False drops the consistency
    constraints (then hmmlearn's Viterbi is the top candidate); edits=None uses the modality's
    missed/duplicate model when it has one, False forbids edits."""
    decoder = PrefixDecoder(model, modality, k, grammar=grammar, edits=edits, target_mass=target_mass)
    observations = tuple(o if isinstance(o, Observation) else Observation(str(o)) for o in observations)
    if not observations:
        raise ValueError("no observation to decode")
    if len(observations) > model.language.max_program_tokens:
        raise ValueError(f"an utterance has at most {model.language.max_program_tokens} tokens, got {len(observations)}")
    for observation in observations:
        decoder.push(observation)
    return decoder.decoding()


def decoding_to_dict(decoding: Decoding) -> dict:
    """The JSON form of `riskchat decode --json`."""
    return {
        "observed": list(decoding.observed),
        "modality": decoding.modality,
        "candidates": [
            {"program": list(c.tokens), "log_joint": c.log_joint, "posterior": c.posterior}
            for c in decoding.candidates
        ],
        "covered_mass": decoding.covered_mass,
        "entropy": decoding.entropy,
        "entropy_lower": decoding.entropy_lower,
        "entropy_derivations": decoding.entropy_derivations,
        "entropy_scope": decoding.entropy_scope,
        "exact_top_k": decoding.exact_top_k,
        "certified": decoding.certified,
        "log_evidence": decoding.log_evidence if math.isfinite(decoding.log_evidence) else None,
    }
