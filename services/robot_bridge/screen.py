"""What the robot's LED screen shows of the confirmation dialog, and the binding of a diver's YES/NO
marker to the question shown at the moment the marker is seen. Pure logic (no Zenoh).

A marker carries no question id: the only question the diver can mean is the one on the screen.
With no question shown, the answer is refused; it is never held for a question that may come.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.answers import answer_confidence
from shared.messages import ConfirmationAnswer, QuestionState, TokenObservation, now

MAX_TRACKED = 256  # question states remembered (open ones are bounded by the decision service)


class NoQuestionShown(ValueError):
    """A YES/NO seen while the screen shows no open question."""


@dataclass
class Screen:
    _latest: dict[str, QuestionState] = field(default_factory=dict)  # question id -> newest state
    shown: QuestionState | None = None

    def on_state(self, state: QuestionState) -> QuestionState | None | bool:
        """Take a question's state; returns the question now shown (None: none) when what the
        screen shows changed, False when it did not."""
        known = self._latest.get(state.question_id)
        if known is not None and known.revision >= state.revision:
            return False  # a repeat (history after recovery) or an older state overtaken
        self._latest[state.question_id] = state
        if len(self._latest) > MAX_TRACKED:
            for question_id in [q for q, s in self._latest.items() if s.status != "open"][: len(self._latest) - MAX_TRACKED]:
                del self._latest[question_id]
        newest = max((s for s in self._latest.values() if s.status == "open"), key=lambda s: (s.instance == state.instance, s.seq), default=None)
        if (newest and newest.question_id) == (self.shown and self.shown.question_id):
            return False
        self.shown = newest
        return newest

    def bind(self, observation: TokenObservation, source: str | None = None) -> ConfirmationAnswer:
        """The answer a YES/NO marker gives to the question on the screen now. `source`: the
        token's source as the bridge names it from its key (default: the one the message names)."""
        source = source or observation.source
        if self.shown is None:
            raise NoQuestionShown(f"{observation.token} from {source} refused: no question is open")
        return ConfirmationAnswer(
            question_id=self.shown.question_id,
            answer_id=f"{source[:40]}.{observation.seq}",
            answer=observation.token,  # type: ignore[arg-type]
            confidence=answer_confidence(observation),
            source=source,
            seq=observation.seq,
            channel="screen",
            stamp=now(),
        )
