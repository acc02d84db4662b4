"""The lifecycle of confirmation questions, owned by the decision service. Pure logic (no Zenoh).

    open --answer YES/NO--> answered
    open --new utterance from the same source, its DELETE, or another program executed--> superseded
    open --time to live passed--> expired
    open --the decision service stops, restarts or defers--> withdrawn

Every transition returns the QuestionState to publish. An answer names its question; one that
names a closed or unknown question is refused with the reason, never applied to another question.
Time is the service's own monotonic clock: nothing here compares clocks of two hosts.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from shared.contract.messages import AnswerReceipt, ConfirmationAnswer, ConfirmationRequest, Decision, QuestionState, Refusal, now

CLOSED_REFUSAL: dict[str, Refusal] = {"answered": "answered", "superseded": "superseded", "expired": "expired", "withdrawn": "withdrawn"}


@dataclass
class Question:
    """A question and what the engine needs to continue the dialog once it is answered."""

    state: QuestionState
    opened_at: float  # monotonic, this process only
    context: Any = None  # the engine's own (candidate set, scored candidates, rounds)
    last_seq: int = -1  # the source's seq of the utterance's EXECUTE: later tokens of the source void the question


@dataclass
class QuestionBook:
    """Every question of one decision service instance; open ones are bounded and expire."""

    instance: str
    ttl_s: float
    max_open: int = 64
    max_closed: int = 256  # closed questions remembered to answer "already answered / expired" truthfully
    seq: int = 0
    _open: OrderedDict[str, Question] = field(default_factory=OrderedDict)
    _closed: OrderedDict[str, QuestionState] = field(default_factory=OrderedDict)
    _receipts: OrderedDict[str, AnswerReceipt] = field(default_factory=OrderedDict)  # answer id -> receipt

    def __post_init__(self) -> None:
        # An answered question must still be remembered when its follow-up is recorded, after the
        # execute decision superseded every other open one.
        self.max_closed = max(self.max_closed, 2 * self.max_open + 1)

    # -- transitions -------------------------------------------------------------------------
    def open(self, request: ConfirmationRequest, source: str, monotonic: float, context: Any = None, last_seq: int = -1) -> list[QuestionState]:
        """Open a question; the transitions to publish (the new question last)."""
        changes = []
        while len(self._open) >= self.max_open:
            oldest = next(iter(self._open))
            changes.append(self._close(oldest, "withdrawn", f"more than {self.max_open} questions open: the oldest is withdrawn"))
        state = QuestionState(
            question_id=request.decision_id,
            utterance_id=request.utterance_id,
            source=source,
            status="open",
            revision=0,
            seq=self._next_seq(),
            instance=self.instance,
            ttl_s=self.ttl_s,
            request=request,
            stamp=now(),
        )
        self._open[state.question_id] = Question(state, monotonic, context, last_seq)
        changes.append(state)
        return changes

    def answer(self, answer: ConfirmationAnswer) -> tuple[Question | None, AnswerReceipt]:
        """Close a question with an answer. (the question, an accepted receipt) when it was open;
        (None, a refusal) otherwise. A re-sent answer gets its first receipt again."""
        earlier = self._receipts.get(answer.answer_id)
        if earlier is not None:
            if earlier.question_id != answer.question_id:  # never another question's receipt
                return None, self._refusal(answer, "reused", f"answer id {answer.answer_id} was already used for question {earlier.question_id}")
            return None, earlier
        question = self._open.get(answer.question_id)
        if question is None:
            closed = self._closed.get(answer.question_id)
            if closed is None:
                receipt = self._refusal(answer, "unknown", f"no question {answer.question_id} (never asked here, or forgotten)")
            else:
                receipt = self._refusal(answer, CLOSED_REFUSAL[closed.status], f"question {answer.question_id} is {closed.status}: {closed.reason}")
            return None, self._remember(receipt)
        problem = choice_problem(question.state.request, answer)
        if problem is not None:  # not remembered: the same answer id may come again with a valid choice
            return None, self._refusal(answer, "bad_choice", f"question {answer.question_id}: {problem}")
        closed_state = self._close(answer.question_id, "answered", f"{answer.answer} from {answer.source} ({answer.channel})", answer=answer)
        question.state = closed_state
        receipt = AnswerReceipt(question_id=answer.question_id, answer_id=answer.answer_id, accepted=True, stamp=now())
        return question, self._remember(receipt)

    def record_follow_up(self, receipt: AnswerReceipt, decision: Decision) -> tuple[QuestionState, AnswerReceipt]:
        """The decision taken on an accepted answer: noted on the answered state and its receipt."""
        state = self._closed[receipt.question_id].model_copy(update={"follow_up": decision.decision_id})
        self._closed[receipt.question_id] = state
        settled = receipt.model_copy(update={"decision": decision})
        self._receipts[receipt.answer_id] = settled
        return state, settled

    def supersede(self, reason: str, keep: Callable[[QuestionState], bool] = lambda state: False) -> list[QuestionState]:
        """Supersede every open question that `keep` does not keep."""
        return [self._close(question_id, "superseded", reason) for question_id, question in list(self._open.items()) if not keep(question.state)]

    def supersede_source(self, source: str, reason: str, after_seq: int | None = None, keep: Callable[[QuestionState], bool] = lambda state: False) -> list[QuestionState]:
        """Supersede the source's open questions that `keep` does not keep; with after_seq, only those
        about utterances that ended before that token (an event may reach this service after its own
        utterance's question)."""
        void = [q for q, question in self._open.items()
                if question.state.source == source and (after_seq is None or question.last_seq < after_seq) and not keep(question.state)]
        return [self._close(question_id, "superseded", reason) for question_id in void]

    def expire(self, monotonic: float) -> list[QuestionState]:
        due = [question_id for question_id, question in self._open.items() if monotonic - question.opened_at >= self.ttl_s]
        return [self._close(question_id, "expired", f"no answer within {self.ttl_s:g} s") for question_id in due]

    def withdraw_all(self, reason: str) -> list[QuestionState]:
        return [self._close(question_id, "withdrawn", reason) for question_id in list(self._open)]

    def adopt_withdrawn(self, states: list[QuestionState], reason: str) -> list[QuestionState]:
        """Questions a previous instance left open (it crashed): withdrawn, and remembered as such."""
        changes = []
        for previous in states:
            state = previous.model_copy(update={"status": "withdrawn", "reason": reason, "revision": previous.revision + 1, "seq": self._next_seq(), "instance": self.instance, "stamp": now()})
            self._remember_closed(state)
            changes.append(state)
        return changes

    # -- queries -----------------------------------------------------------------------------
    def open_states(self) -> list[QuestionState]:
        return [question.state for question in self._open.values()]

    def state_of(self, question_id: str) -> QuestionState | None:
        question = self._open.get(question_id)
        return question.state if question is not None else self._closed.get(question_id)

    def newest_open(self) -> QuestionState | None:
        return next(reversed(self._open.values())).state if self._open else None

    # -- internals ---------------------------------------------------------------------------
    def _close(self, question_id: str, status: str, reason: str, answer: ConfirmationAnswer | None = None) -> QuestionState:
        question = self._open.pop(question_id)
        state = question.state.model_copy(
            update={"status": status, "reason": reason[:2000], "revision": question.state.revision + 1, "seq": self._next_seq(), "answer": answer, "stamp": now()}
        )
        self._remember_closed(state)
        return state

    def _remember_closed(self, state: QuestionState) -> None:
        self._closed[state.question_id] = state
        while len(self._closed) > self.max_closed:
            self._closed.popitem(last=False)

    def _refusal(self, answer: ConfirmationAnswer, refusal: Refusal, reason: str) -> AnswerReceipt:
        return AnswerReceipt(question_id=answer.question_id, answer_id=answer.answer_id, accepted=False, refusal=refusal, reason=reason[:2000], stamp=now())

    def _remember(self, receipt: AnswerReceipt) -> AnswerReceipt:
        self._receipts[receipt.answer_id] = receipt
        while len(self._receipts) > self.max_closed:
            self._receipts.popitem(last=False)
        return receipt

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq


def choice_problem(request: ConfirmationRequest, answer: ConfirmationAnswer) -> str | None:
    """Why the answer cannot answer the request, or None: a multiple choice takes a choice it
    offers (with YES) or NO; a YES/NO question takes no choice."""
    if answer.choice is not None and answer.answer != "YES":
        return "a choice comes with YES"
    if not request.options:
        return None if answer.choice is None else "it is a YES/NO question, not a choice"
    if answer.answer == "YES" and answer.choice is None:
        return f"choose one of its {len(request.options)} options by number, or answer NO"
    if answer.choice is not None and answer.choice > len(request.options):
        return f"option {answer.choice} is not offered (1-{len(request.options)})"
    return None


@dataclass(frozen=True)
class OpenQuestionFile:
    """The open questions on disk, so that an instance that crashed has them withdrawn by the next."""

    path: Path

    def save(self, states: list[QuestionState]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        try:
            with open(partial, "w") as out:
                out.write(json.dumps([state.model_dump(mode="json") for state in states]))
                out.flush()
                os.fsync(out.fileno())
            os.replace(partial, self.path)  # atomic: a reader sees the old list or the new one, whole
        finally:
            partial.unlink(missing_ok=True)

    def load(self) -> list[QuestionState]:
        """The questions left open; a file that does not parse is reported by the caller."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return []
        return [QuestionState.model_validate(entry, strict=False) for entry in json.loads(text)]
