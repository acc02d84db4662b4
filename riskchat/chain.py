"""The chain in one process, with the same code the services run: decode, price, decide.

Used by `riskchat decide`, the in-process side of the benchmarks, and calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from services.decision.engine import DecisionEngine, DecisionSettings, Outcome
from services.decision.policy import Policy, load_calibration, load_policy_config, make_policy
from services.decision.pricing import TRAJECTORY_POINTS, decision_assessments, programs_to_price
from services.dialog.candidates import candidate_set as decoded_candidate_set, observations_of, require_complete
from services.decision.speculation import Speculation
from services.dialog.decoder import Decoding, Observation, decode
from services.dialog.prefixes import PrefixDecoders
from services.dialog.hmm import DialogModel, load_model
from services.dialog.settings import DialogSettings
from shared.robot.pricing import BatchPricer
from shared.contract.messages import CandidateSet, ProgramAssessment, TokenObservation, Utterance, new_id, now


@dataclass
class InProcessChain:
    model: DialogModel
    pricer: BatchPricer
    engine: DecisionEngine
    k: int = 64
    target_mass: float | None = None  # the dialog's: candidates until their posteriors sum to this
    last_decoding: Decoding | None = field(default=None, init=False)

    @classmethod
    def build(cls, policy: str | None = None, assessors: str | None = None, k: int = 64) -> "InProcessChain":
        settings = DecisionSettings.load(assessor_set=assessors)
        engine = DecisionEngine(make_policy(policy, load_policy_config(), load_calibration(settings.assessor_set)), settings)
        return cls(load_model(), BatchPricer(), engine, k, DialogSettings.load().target_mass)

    @property
    def policy(self) -> Policy:
        return self.engine.policy

    def candidate_set(self, tokens: Sequence[str], modality: str, likelihoods: Sequence[dict] | None = None, programming_time_s: float = 0.0,
                      utterance: Utterance | None = None, perceived: Sequence[TokenObservation] | None = None) -> CandidateSet:
        """The dialog's CandidateSet for the tokens; `utterance`: the one they were assembled into
        (its source, seq, stamps and completeness reach the decision), else one made here;
        `perceived`: the tokens' observations, whose perceiver estimates (P(insertion), P(missed))
        feed the decoder's edit channel as they do in the dialog service (instead of `likelihoods`)."""
        require_complete(tokens, self.model.language)
        if utterance is not None and (utterance.observed != tuple(tokens) or utterance.modality != modality):
            raise ValueError("the utterance given is not of these tokens and modality")
        # An empty likelihood is hard evidence, as the dialog reads it (candidates.observations_of).
        if perceived is not None:
            if [o.token for o in perceived] != list(tokens):
                raise ValueError("the observations given are not of these tokens")
            observations = observations_of(perceived)
        else:
            observations = [Observation(t, (likelihoods[i] or None) if likelihoods else None) for i, t in enumerate(tokens)]
        decoding = decode(self.model, observations, modality, self.k, target_mass=self.target_mass)
        self.last_decoding = decoding
        stamp = now()
        utterance = utterance or Utterance(
            utterance_id=new_id(),
            source="in-process",
            modality=modality,  # type: ignore[arg-type]
            observed=tuple(tokens),
            first_seq=0,
            last_seq=max(len(tokens) - 1, 0),
            complete=True,
            started_at=stamp - programming_time_s,
            ended_at=stamp,
        )
        return decoded_candidate_set(utterance, decoding, stamp, self.model.language)

    def price(self, candidate_set: CandidateSet) -> list[ProgramAssessment]:
        programs = programs_to_price(candidate_set, self.engine.settings.price_top)
        if not programs:
            return []
        return decision_assessments(self.price_programs(programs))

    def price_programs(self, programs: Sequence[Sequence[str]]) -> list[ProgramAssessment]:
        """The programs' assessments as the simulator gives them to the decision."""
        return self.pricer.price(self.engine.settings.assessor_set, programs, trajectory_points=TRAJECTORY_POINTS)

    def decide(self, tokens: Sequence[str], modality: str = "keyboard", likelihoods: Sequence[dict] | None = None, programming_time_s: float = 0.0,
               utterance: Utterance | None = None, perceived: Sequence[TokenObservation] | None = None) -> tuple[CandidateSet, list[ProgramAssessment], Outcome]:
        candidate_set = self.candidate_set(tokens, modality, likelihoods, programming_time_s, utterance, perceived)
        assessments = self.price(candidate_set)
        return candidate_set, assessments, self.engine.on_candidates(candidate_set, assessments)


@dataclass
class AsEntered:
    """The chain fed as the services are: tokens one by one into the dialog's prefix decoders, each
    prefix looked ahead and its programs priced into the decision's speculation cache when
    `look_ahead` (a paced entry: the services have time between tokens), else not (a burst).
    `execute()` is then the work EXECUTE leaves, the part the bus benchmark times."""

    chain: InProcessChain
    source: str = "in-process"
    prefixes: PrefixDecoders = field(init=False)
    speculation: Speculation = field(init=False, default_factory=Speculation)
    _tokens: list[TokenObservation] = field(init=False, default_factory=list)
    _seq: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.prefixes = PrefixDecoders(self.chain.model, self.chain.k, self.chain.target_mass)

    def enter(self, tokens: Sequence[str], modality: str, look_ahead: bool) -> None:
        """Every token but EXECUTE, of a new utterance."""
        self._tokens = []
        for token in tokens:
            observation = TokenObservation(source=self.source, seq=self._seq, stamp=now(), modality=modality, token=token)  # type: ignore[arg-type]
            self._seq += 1
            if self._tokens:
                self.prefixes.advanced(self.source, observation)
            else:
                self.prefixes.started(self.source, observation)
                self.speculation.drop(self.source)
            self._tokens.append(observation)
            ahead = self.prefixes.look_ahead() if look_ahead else None
            if ahead is not None and ahead.programs:
                self.speculation.ahead(self.source, ahead.programs, self.chain.engine.settings.price_top)
                while self.speculation.speculate(self.chain.price_programs):
                    pass

    def execute(self) -> tuple[CandidateSet, Outcome]:
        """EXECUTE: its decoding (from the prefix or the look-ahead), pricing what the cache lacks, the policy."""
        modality = self._tokens[0].modality
        last = TokenObservation(source=self.source, seq=self._seq, stamp=now(), modality=modality, token=self.chain.model.language.execute)
        self._seq += 1
        observations = [*self._tokens, last]
        decoding = self.prefixes.completed(self.source, observations, modality)
        stamp = now()
        utterance = Utterance(utterance_id=new_id(), source=self.source, modality=modality, observed=tuple(o.token for o in observations),  # type: ignore[arg-type]
                              first_seq=observations[0].seq, last_seq=last.seq, complete=True, started_at=observations[0].stamp, ended_at=stamp)
        candidate_set = decoded_candidate_set(utterance, decoding, stamp, self.chain.model.language)
        self.speculation.drop(self.source)
        programs = programs_to_price(candidate_set, self.chain.engine.settings.price_top)
        assessments, _ = self.speculation.price(programs, self.chain.price_programs) if programs else ([], 0)
        return candidate_set, self.chain.engine.on_candidates(candidate_set, decision_assessments(assessments))
