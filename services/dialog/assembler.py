"""Assembling utterances from the token stream: until EXECUTE, DELETE restarts, gaps are flagged.
YES/NO are never part of a program: the robot bridge binds them to the question its screen shows.
Pure logic over the contract's messages."""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.language import Language
from shared.messages import TokenObservation, Utterance, new_id


class TokenRefused(ValueError):
    """A token that cannot be used where it arrived (reported, then ignored)."""


@dataclass(frozen=True)
class Completed:
    utterance: Utterance
    observations: tuple[TokenObservation, ...]


@dataclass(frozen=True)
class AnswerToken:
    """YES or NO: not part of any utterance (the robot bridge binds it to a question)."""

    observation: TokenObservation


@dataclass(frozen=True)
class Cleared:
    observation: TokenObservation
    discarded: int


@dataclass(frozen=True)
class Accepted:
    observation: TokenObservation


Event = Completed | AnswerToken | Cleared | Accepted


@dataclass
class UtteranceAssembler:
    """One utterance in progress per source: a diver's markers and a laptop's keyboard never mix."""

    language: Language
    max_tokens: int = 128
    _pending: dict[str, list[TokenObservation]] = field(default_factory=dict)
    _next_seq: dict[str, int] = field(default_factory=dict)
    _gaps: dict[str, list[str]] = field(default_factory=dict)

    def feed(self, observation: TokenObservation) -> Event | None:
        """Take one observation; return what it completed, or None for a duplicate delivery."""
        expected = self._next_seq.get(observation.source)
        if expected is not None and observation.seq < expected and observation.seq != 0:
            return None  # a re-delivery of a token already taken
        source = observation.source
        if expected is not None and observation.seq > expected:
            self._gaps.setdefault(source, []).append(f"tokens {expected}..{observation.seq - 1} from {source} were lost")
        self._next_seq[source] = observation.seq + 1
        token = observation.token
        if token in (self.language.yes, self.language.no):
            return AnswerToken(observation)
        pending = self._pending.setdefault(source, [])
        if token == self.language.delete:
            discarded = len(pending)
            self._reset(source)
            return Cleared(observation, discarded)
        pending.append(observation)
        if len(pending) > self.max_tokens:
            self._reset(source)
            raise TokenRefused(f"utterance longer than {self.max_tokens} tokens without EXECUTE: discarded, please start again")
        if token != self.language.execute:
            return Accepted(observation)
        observations = tuple(pending)
        gaps = self._gaps.get(source, [])
        utterance = Utterance(
            utterance_id=new_id(),
            source=observations[0].source,
            modality=observations[-1].modality,
            observed=tuple(o.token for o in observations),
            first_seq=observations[0].seq,
            last_seq=observations[-1].seq,
            complete=not gaps,
            issue="; ".join(gaps)[:2000],
            started_at=observations[0].stamp,
            ended_at=observations[-1].stamp,
        )
        self._reset(source)
        return Completed(utterance, observations)

    def pending(self, source: str) -> tuple[str, ...]:
        return tuple(o.token for o in self._pending.get(source, ()))

    def _reset(self, source: str) -> None:
        self._pending.pop(source, None)
        self._gaps.pop(source, None)
