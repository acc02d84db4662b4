"""Every message on the riskchat bus: frozen pydantic v2 models with a schema name and version.

Rules common to all: unknown fields are refused, floats are finite, strings, lists and maps are
bounded, and tokens must belong to the language. The codec (shared.contract.codec) wraps a model in an
envelope carrying its schema name and version.
"""

from __future__ import annotations

import hashlib
import time
import uuid
from typing import Annotated, ClassVar, Literal, Sequence

import numpy as np

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

from shared.contract.language import load_language

MAX_PROGRAM_TOKENS = 128
MAX_CANDIDATES = 1024
MAX_TRAJECTORY_POINTS = 256
MAX_TEXT = 2000
MAX_OPTIONS = 9  # a multiple-choice question's options, one per number marker 1-9 of the language


# A Literal of the vocabulary: validated natively by pydantic-core, and listed in the JSON Schema.
Token = Literal[load_language().vocabulary]  # type: ignore[valid-type]
Identifier = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")]
Text = Annotated[str, StringConstraints(max_length=MAX_TEXT)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Finite = float  # allow_inf_nan=False on the model config makes every float finite
NonNegative = Annotated[float, Field(ge=0.0)]
TokenSeq = Annotated[tuple[Token, ...], Field(max_length=MAX_PROGRAM_TOKENS)]
AssessorValues = Annotated[dict[Annotated[str, StringConstraints(min_length=1, max_length=48)], float], Field(max_length=32)]
Hex64 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]


def new_id() -> str:
    return uuid.uuid4().hex


def now() -> float:
    return time.time()


def program_hash(tokens: tuple[str, ...] | list[str]) -> str:
    """SHA-256 of a program's tokens, the form the robot bridge checks before executing."""
    return hashlib.sha256(" ".join(tokens).encode()).hexdigest()


class Message(BaseModel):
    """Base of every bus message."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)
    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int] = 1


Modality = Literal["keyboard", "gesture", "fiducial"]
MODALITIES: tuple[str, ...] = ("keyboard", "gesture", "fiducial")


class TokenObservation(Message):
    """One perceived token with the perceiver's likelihood over the whole vocabulary."""

    SCHEMA: ClassVar[str] = "TokenObservation"
    source: Identifier = Field(description="the perceiver instance; sequence numbers are per source")
    seq: int = Field(ge=0, description="sequence number, +1 per token from this source")
    stamp: Finite = Field(ge=0, description="unix time of the observation, seconds")
    modality: Modality
    token: Token = Field(description="the most likely token as perceived")
    likelihood: Annotated[dict[Token, Probability], Field(max_length=64)] = Field(
        default_factory=dict,
        description="P(observed evidence | token) for tokens of the vocabulary; empty means hard evidence",
    )
    frame: int | None = Field(default=None, ge=0, description="frame index where the token was read, if any")
    p_insertion: Probability | None = Field(
        default=None, description="P(this showing continues the previous one): the token is an insertion; None: not estimated"
    )
    p_missed: Probability | None = Field(
        default=None, description="P(a showing of this token was merged into this one): a token missed beside it; None: not estimated"
    )


class GestureInput(Message):
    """An oriented mouse gesture: its angle, or the stroke it was drawn as."""

    SCHEMA: ClassVar[str] = "GestureInput"
    source: Identifier
    seq: int = Field(ge=0)
    stamp: Finite = Field(ge=0)
    angle_deg: Finite | None = Field(default=None, ge=-3600.0, le=3600.0)
    stroke: Annotated[tuple[tuple[float, float], ...], Field(max_length=4096)] = ()


class PlayRequest(Message):
    """Ask perception to play a fiducial source (an embedded clip's name, a video file or a folder)."""

    SCHEMA: ClassVar[str] = "PlayRequest"
    request_id: Identifier
    source: Annotated[str, StringConstraints(min_length=1, max_length=1024)]
    realtime: bool = Field(default=False, description="pace frames at the clip's frame rate")
    fps: Annotated[float, Field(gt=0.0, le=1000.0)] | None = Field(
        default=None, description="the source's frame rate when it declares none (a folder of images); overrides a file's"
    )


class Frame(Message):
    """A camera frame published on the bus (JPEG or PNG bytes)."""

    SCHEMA: ClassVar[str] = "Frame"
    source: Identifier
    index: int = Field(ge=0)
    stamp: Finite = Field(ge=0)
    image: Annotated[bytes, Field(min_length=1, max_length=3 * 1024 * 1024)]
    end_of_stream: bool = False
    fps: Annotated[float, Field(gt=0.0, le=1000.0)] | None = Field(
        default=None, description="the camera's frame rate: frame times are index / fps; None: the stamps are capture times"
    )


class Candidate(Message):
    SCHEMA: ClassVar[str] = "Candidate"
    tokens: TokenSeq
    log_joint: Annotated[float, Field(le=0.0)]
    posterior: Probability


class Utterance(Message):
    """The observed tokens from the first after a reset up to EXECUTE."""

    SCHEMA: ClassVar[str] = "Utterance"
    utterance_id: Identifier
    source: Identifier
    modality: Modality
    observed: TokenSeq
    first_seq: int = Field(ge=0)
    last_seq: int = Field(ge=0)
    complete: bool = Field(description="false when sequence numbers had a gap: a token was lost")
    issue: Text = ""
    started_at: Finite = Field(ge=0, description="stamp of the first token")
    ended_at: Finite = Field(ge=0, description="stamp of EXECUTE")


class CandidateSet(Message):
    """The K most likely consistent programs for an utterance, with exact posteriors."""

    SCHEMA: ClassVar[str] = "CandidateSet"
    VERSION: ClassVar[int] = 2
    utterance: Utterance
    candidates: Annotated[tuple[Candidate, ...], Field(max_length=MAX_CANDIDATES)]
    covered_mass: Probability
    entropy: NonNegative
    log_evidence: Finite | None = Field(description="log P(observations), every consistent program summed; None: no consistent program explains them")
    observed_is_program: bool = Field(description="the observed tokens, as entered, are themselves a consistent program")
    stamp: Finite = Field(ge=0)

    @property
    def repaired(self) -> bool:
        """The top candidate is not the program as entered: executing it would run a repair."""
        return not self.candidates or not self.observed_is_program or self.candidates[0].tokens != self.utterance.observed


# The compact wire form of a pricing batch (#17): token ids and results as packed little-endian
# arrays, so a worker neither re-parses token strings nor validates thousands of nested models. The
# envelope is validated by pydantic, the arrays' shapes and bounds by the validators below (numpy).
TOKEN_ID_DTYPE = "<u2"
OFFSET_DTYPE = "<u4"
FLOAT_DTYPE = "<f8"
_VOCABULARY = load_language().vocabulary
MAX_TRAJECTORY_FLOATS = MAX_CANDIDATES * MAX_TRAJECTORY_POINTS * 3
MAX_ASSESSORS = 32


def vocabulary_hash(vocabulary: tuple[str, ...] = _VOCABULARY) -> str:
    """SHA-256 of the vocabulary in id order: two sides agree on token ids only if it matches."""
    return hashlib.sha256("\n".join(vocabulary).encode()).hexdigest()


def _packed(data: bytes, dtype: str, what: str) -> np.ndarray:
    item = np.dtype(dtype).itemsize
    if len(data) % item:
        raise ValueError(f"{what}: {len(data)} bytes is not a whole number of {dtype} values")
    return np.frombuffer(data, dtype=dtype)


class SimulationRequest(Message):
    """A batch of programs to price: program i is token_ids[offsets[i]:offsets[i + 1]], ids into
    the vocabulary whose hash is language_hash."""

    SCHEMA: ClassVar[str] = "SimulationRequest"
    VERSION: ClassVar[int] = 2
    request_id: Identifier
    assessor_set: Identifier
    language_hash: Hex64 = Field(description="vocabulary_hash() of the sender's language: the ids are positions in it")
    token_ids: bytes = Field(max_length=MAX_CANDIDATES * MAX_PROGRAM_TOKENS * 2, description="uint16 little-endian token ids, every program's in turn")
    offsets: bytes = Field(min_length=8, max_length=(MAX_CANDIDATES + 1) * 4, description="uint32 little-endian, programs + 1 values from 0 to len(token ids)")
    trajectory_points: int = Field(default=32, ge=0, le=MAX_TRAJECTORY_POINTS)

    @model_validator(mode="after")
    def _arrays_in_bounds(self) -> "SimulationRequest":
        ids = _packed(self.token_ids, TOKEN_ID_DTYPE, "token_ids")
        offsets = _packed(self.offsets, OFFSET_DTYPE, "offsets").astype(np.int64)
        lengths = np.diff(offsets)
        if offsets[0] != 0 or offsets[-1] != len(ids):
            raise ValueError(f"offsets must run from 0 to the {len(ids)} token ids")
        if (lengths < 1).any() or (lengths > MAX_PROGRAM_TOKENS).any():
            raise ValueError(f"every program needs 1 to {MAX_PROGRAM_TOKENS} tokens")
        if len(ids) and int(ids.max()) >= len(_VOCABULARY):
            raise ValueError(f"token id {int(ids.max())} is outside the {len(_VOCABULARY)}-token vocabulary")
        return self

    @classmethod
    def pack(cls, request_id: str, assessor_set: str, programs: Sequence[Sequence[str]], trajectory_points: int = 32) -> "SimulationRequest":
        """The request for token programs (a token outside the vocabulary raises ValueError)."""
        index = _TOKEN_INDEX
        try:
            ids = np.fromiter((index[t] for program in programs for t in program), dtype=TOKEN_ID_DTYPE)
        except KeyError as exc:
            raise ValueError(f"{exc.args[0]!r} is not a token of the language") from None
        offsets = np.zeros(len(programs) + 1, dtype=OFFSET_DTYPE)
        np.cumsum(np.fromiter(map(len, programs), dtype=np.int64, count=len(programs)), out=offsets[1:])
        return cls(request_id=request_id, assessor_set=assessor_set, language_hash=vocabulary_hash(), token_ids=ids.tobytes(),
                   offsets=offsets.tobytes(), trajectory_points=trajectory_points)

    @property
    def size(self) -> int:
        return len(self.offsets) // 4 - 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The token ids and the offsets, as read-only numpy views of the payload."""
        return np.frombuffer(self.token_ids, dtype=TOKEN_ID_DTYPE), np.frombuffer(self.offsets, dtype=OFFSET_DTYPE)

    def programs(self) -> list[tuple[str, ...]]:
        """The token programs (ids already bounded by the validator)."""
        tokens = [_VOCABULARY[i] for i in np.frombuffer(self.token_ids, dtype=TOKEN_ID_DTYPE).tolist()]
        bounds = np.frombuffer(self.offsets, dtype=OFFSET_DTYPE).tolist()
        return [tuple(tokens[start:stop]) for start, stop in zip(bounds[:-1], bounds[1:])]


_TOKEN_INDEX = {token: index for index, token in enumerate(_VOCABULARY)}


class ProgramAssessment(Message):
    SCHEMA: ClassVar[str] = "ProgramAssessment"
    assessors: AssessorValues = Field(default_factory=dict)
    cost: NonNegative | None = Field(description="None: this program could not be simulated (see error)")
    trajectory: Annotated[tuple[tuple[float, float, float], ...], Field(max_length=MAX_TRAJECTORY_POINTS)] = ()
    error: Text = ""
    # A stochastic program (FOLLOW) is simulated once per sampled target track: `cost` is then the
    # mean over the tracks and cost_risk the risk measure named by risk_measure (e.g. "CVaR0.9").
    cost_risk: NonNegative | None = Field(None, description="stochastic programs only: the cost's risk measure over the sampled outcomes")
    risk_measure: Text = ""


class SimulationResult(Message):
    """The assessments of a request's programs, in order, as packed float64 arrays: cost NaN where
    the program could not be simulated (its error in errors), cost_risk NaN for deterministic ones."""

    SCHEMA: ClassVar[str] = "SimulationResult"
    VERSION: ClassVar[int] = 2
    request_id: Identifier
    worker_id: Identifier
    assessor_set: Identifier
    count: int = Field(ge=0, le=MAX_CANDIDATES)
    assessor_names: Annotated[tuple[Annotated[str, StringConstraints(min_length=1, max_length=48)], ...], Field(max_length=MAX_ASSESSORS)] = ()
    assessors: bytes = Field(b"", max_length=MAX_CANDIDATES * MAX_ASSESSORS * 8, description="float64 (count, len(assessor_names))")
    cost: bytes = Field(b"", max_length=MAX_CANDIDATES * 8, description="float64 (count,), NaN: not simulated")
    cost_risk: bytes = Field(b"", max_length=MAX_CANDIDATES * 8, description="float64 (count,), NaN: not a stochastic program")
    risk_measure: Text = ""
    trajectory_points: int = Field(0, ge=0, le=MAX_TRAJECTORY_POINTS)
    trajectories: bytes = Field(b"", max_length=MAX_TRAJECTORY_FLOATS * 8, description="float64 (count, trajectory_points, 3) x, y, z")
    errors: Annotated[tuple[tuple[Annotated[int, Field(ge=0, lt=MAX_CANDIDATES)], Text], ...], Field(max_length=MAX_CANDIDATES)] = ()
    elapsed_s: NonNegative

    @model_validator(mode="after")
    def _arrays_in_bounds(self) -> "SimulationResult":
        n = self.count
        shapes = {"assessors": n * len(self.assessor_names), "cost": n, "cost_risk": n, "trajectories": n * self.trajectory_points * 3}
        for name, expected in shapes.items():
            values = _packed(getattr(self, name), FLOAT_DTYPE, name)
            if len(values) != expected:
                raise ValueError(f"{name} holds {len(values)} values, expected {expected} for {n} programs")
            if np.isinf(values).any():
                raise ValueError(f"{name} holds an infinite value")
        cost, risk = _packed(self.cost, FLOAT_DTYPE, "cost"), _packed(self.cost_risk, FLOAT_DTYPE, "cost_risk")
        if (cost < 0).any() or (risk < 0).any():
            raise ValueError("a cost is negative")
        if any(index >= n for index, _ in self.errors):
            raise ValueError(f"an error names a program outside the {n} of the result")
        return self

    def assessments(self) -> tuple[ProgramAssessment, ...]:
        """One ProgramAssessment per program, in order (built without re-validation: the arrays are checked)."""
        names = self.assessor_names
        n, points = self.count, self.trajectory_points
        values = np.frombuffer(self.assessors, dtype=FLOAT_DTYPE).reshape(n, len(names)).tolist()
        costs = np.frombuffer(self.cost, dtype=FLOAT_DTYPE).tolist()
        risks = np.frombuffer(self.cost_risk, dtype=FLOAT_DTYPE).tolist()
        paths = np.frombuffer(self.trajectories, dtype=FLOAT_DTYPE).reshape(n, points, 3).tolist() if points else None
        errors = dict(self.errors)
        construct = ProgramAssessment.model_construct
        out = []
        for row in range(n):
            if costs[row] != costs[row]:  # NaN: not simulated
                out.append(construct(assessors={}, cost=None, trajectory=(), error=errors.get(row, "not simulated"), cost_risk=None, risk_measure=""))
                continue
            risky = risks[row] == risks[row]
            out.append(construct(assessors=dict(zip(names, values[row])), cost=costs[row],
                                 trajectory=tuple(map(tuple, paths[row])) if paths is not None else (), error="",
                                 cost_risk=risks[row] if risky else None, risk_measure=self.risk_measure if risky else ""))
        return tuple(out)


Action = Literal["execute", "confirm", "reject"]
EXECUTE: Action = "execute"
CONFIRM: Action = "confirm"
REJECT: Action = "reject"


class ScoredCandidate(Message):
    SCHEMA: ClassVar[str] = "ScoredCandidate"
    tokens: TokenSeq
    posterior: Probability
    cost: NonNegative | None


class Decision(Message):
    """What the robot decided about an utterance, with every number behind it."""

    SCHEMA: ClassVar[str] = "Decision"
    decision_id: Identifier
    utterance_id: Identifier
    action: Action
    deferred: bool = Field(default=False, description="too costly even when certain: never executed")
    reason: Text
    policy: Identifier
    program: TokenSeq
    posterior: Probability
    cost: NonNegative | None
    rho: NonNegative | None
    threshold: NonNegative | None
    assessors: AssessorValues = Field(default_factory=dict)
    candidates: Annotated[tuple[ScoredCandidate, ...], Field(max_length=MAX_CANDIDATES)] = ()
    cost_known: bool
    round: int = Field(default=0, ge=0, le=64, description="confirmation rounds so far for this utterance")
    stamp: Finite = Field(ge=0)


class TokenQuestion(Message):
    """One token a question is about (Sattar and Little, ICRA 2014): the token shown at `position`
    and the likely alternative. YES confirms the token shown; NO modifies it to the alternative."""

    SCHEMA: ClassVar[str] = "TokenQuestion"
    position: int = Field(ge=0, le=MAX_PROGRAM_TOKENS)
    shown: Token
    alternative: Token


class ConfirmationRequest(Message):
    """What the operator is asked: the program, its numbers and the doubtful tokens. The question's
    id is the id of the confirm decision that asked it."""

    SCHEMA: ClassVar[str] = "ConfirmationRequest"
    VERSION: ClassVar[int] = 3  # asked: the tokens a question is about (2); options: a multiple choice (3)
    decision_id: Identifier
    utterance_id: Identifier
    program: TokenSeq
    question: Text
    assessors: AssessorValues = Field(default_factory=dict)
    expected: AssessorValues = Field(default_factory=dict, description="what the operator would expect")
    costly_positions: Annotated[tuple[Annotated[int, Field(ge=0)], ...], Field(max_length=MAX_PROGRAM_TOKENS)] = ()
    alternatives: Annotated[tuple[ScoredCandidate, ...], Field(max_length=16)] = ()
    asked: Annotated[tuple[TokenQuestion, ...], Field(max_length=4, description="empty: a YES/NO about the whole program; else about these tokens only")] = ()
    options: Annotated[tuple[ScoredCandidate, ...], Field(max_length=MAX_OPTIONS, description=(
        "a multiple choice: option i (from 1, the number marker shown) is options[i - 1]; answered by a choice or NO. Empty: a YES/NO question"))] = ()
    stamp: Finite = Field(ge=0)


Answer = Literal["YES", "NO"]
AnswerChannel = Literal["operator", "screen"]


class ConfirmationAnswer(Message):
    """An answer to one question, named by its id. `screen`: a YES/NO marker that the robot bound to
    the question its LED screen showed when the marker was seen; `operator`: a console, `say` or any
    program that saw the question itself."""

    SCHEMA: ClassVar[str] = "ConfirmationAnswer"
    VERSION: ClassVar[int] = 3  # choice (3)
    question_id: Identifier
    answer_id: Identifier = Field(description="unique per answer: a re-sent copy gets the same receipt")
    answer: Answer
    confidence: Probability = Field(description="P(the operator meant this answer | what was perceived)")
    source: Identifier
    seq: int = Field(ge=0)
    channel: AnswerChannel = "operator"
    choice: int | None = Field(default=None, ge=1, le=MAX_OPTIONS, description=(
        "a multiple-choice question's option chosen (from 1), sent with answer YES; None: a YES/NO answer"))
    stamp: Finite = Field(ge=0)


QuestionStatus = Literal["open", "answered", "superseded", "expired", "withdrawn"]
OPEN: QuestionStatus = "open"
# bad_choice: a choice the question does not offer, or a YES without one to a multiple choice.
Refusal = Literal["", "unknown", "expired", "superseded", "withdrawn", "answered", "reused", "no_question", "unreachable", "bad_choice"]


class QuestionState(Message):
    """One question's state after a transition: open, then answered | superseded | expired | withdrawn.

    `revision` counts the question's own transitions; `seq` counts every transition of the decision
    instance that owns it, so a client orders updates without comparing clocks."""

    SCHEMA: ClassVar[str] = "QuestionState"
    VERSION: ClassVar[int] = 3  # its request and answer are of version 3
    question_id: Identifier
    utterance_id: Identifier
    source: Identifier = Field(description="the operator (token source) whose utterance is asked about")
    status: QuestionStatus
    reason: Text = ""
    revision: int = Field(ge=0)
    seq: int = Field(ge=0)
    instance: Identifier = Field(description="the decision service instance that owns the question")
    ttl_s: NonNegative = Field(description="the question expires this long after it opened")
    request: ConfirmationRequest
    answer: ConfirmationAnswer | None = None
    follow_up: Identifier | None = Field(default=None, description="the decision taken on the answer")
    stamp: Finite = Field(ge=0)


class QuestionsQuery(Message):
    """Ask the decision service for its questions: one by id, or every open one."""

    SCHEMA: ClassVar[str] = "QuestionsQuery"
    question_id: Identifier | None = None


class QuestionList(Message):
    SCHEMA: ClassVar[str] = "QuestionList"
    VERSION: ClassVar[int] = 3  # its questions carry ConfirmationRequests of version 3
    instance: Identifier
    seq: int = Field(ge=0, description="the instance's transition counter when the list was taken")
    questions: Annotated[tuple[QuestionState, ...], Field(max_length=MAX_CANDIDATES)]


class AnswerReceipt(Message):
    """The decision service's reply to an answer: accepted, or refused with the reason."""

    SCHEMA: ClassVar[str] = "AnswerReceipt"
    VERSION: ClassVar[int] = 2  # refusal bad_choice (2)
    question_id: Identifier
    answer_id: Identifier
    accepted: bool
    refusal: Refusal = ""
    reason: Text = ""
    decision: Decision | None = Field(default=None, description="the decision taken on an accepted answer")
    stamp: Finite = Field(ge=0)


UtteranceEventKind = Literal["started", "cleared"]


class UtteranceEvent(Message):
    """A source began a new utterance (its first token) or discarded the one in progress (DELETE):
    either way the source has moved on, and its open questions are superseded at once, not when
    the new program's EXECUTE has been decoded."""

    SCHEMA: ClassVar[str] = "UtteranceEvent"
    source: Identifier
    kind: UtteranceEventKind
    seq: int = Field(ge=0)
    discarded: int = Field(ge=0, description="tokens dropped (cleared); 0 for started")
    stamp: Finite = Field(ge=0)


class LookAhead(Message):
    """What an utterance in progress would decode to if EXECUTE came next, computed by the dialog
    between tokens: programs the decision may price ahead. Never decided on: only a CandidateSet
    is. Superseded by the source's next LookAhead, its next utterance or a DELETE."""

    SCHEMA: ClassVar[str] = "LookAhead"
    source: Identifier
    last_seq: int = Field(ge=0, description="the utterance's last token so far; EXECUTE would be the next")
    programs: Annotated[tuple[TokenSeq, ...], Field(max_length=MAX_CANDIDATES)] = Field(description="most likely first")
    stamp: Finite = Field(ge=0)


class BridgeCommand(Message):
    """An accepted program for one robot, signed end to end over every field but the signature."""

    SCHEMA: ClassVar[str] = "BridgeCommand"
    VERSION: ClassVar[int] = 2
    command_id: Identifier
    decision_id: Identifier
    robot_id: Identifier = Field(description="the robot that may execute it: any other refuses it")
    counter: int = Field(ge=1, le=2**63 - 1, description="strictly increasing per signer, kept across restarts; the bridge refuses one not above the highest it accepted")
    program: TokenSeq
    program_hash: Hex64
    nonce: Hex64
    expires_at: Finite = Field(ge=0)
    signature: Hex64


# interrupted: the bridge restarted while executing; the detail says where it stopped.
BridgeStage = Literal["received", "completed", "refused", "failsafe", "interrupted"]


class BridgeAck(Message):
    SCHEMA: ClassVar[str] = "BridgeAck"
    VERSION: ClassVar[int] = 2
    command_id: Identifier
    decision_id: Identifier
    stage: BridgeStage
    detail: Text = ""
    stamp: Finite = Field(ge=0)


LedKind = Literal["token", "decision", "question", "status"]


class LedAck(Message):
    """What the robot's LED screen shows: one accepted token, a decision, the question, or a status."""

    SCHEMA: ClassVar[str] = "LedAck"
    VERSION: ClassVar[int] = 2
    kind: LedKind
    text: Annotated[str, StringConstraints(max_length=32)]
    ref: Identifier
    stamp: Finite = Field(ge=0)


class Heartbeat(Message):
    """The tether side is alive: the robot bridge's watchdog listens for these."""

    SCHEMA: ClassVar[str] = "Heartbeat"
    source: Identifier
    seq: int = Field(ge=0)
    stamp: Finite = Field(ge=0)


class Telemetry(Message):
    """The robot's state as its driver reports it."""

    SCHEMA: ClassVar[str] = "Telemetry"
    state: Annotated[str, StringConstraints(max_length=32)]
    command_id: Identifier | None = None
    progress: Probability = 0.0
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    detail: Text = ""
    stamp: Finite = Field(ge=0)


class ServiceError(Message):
    SCHEMA: ClassVar[str] = "ServiceError"
    service: Identifier
    instance: Identifier
    key: Annotated[str, StringConstraints(max_length=256)]
    error: Text
    payload_bytes: int = Field(ge=0)
    stamp: Finite = Field(ge=0)


class ServiceInfoQuery(Message):
    """Ask one service instance who it is (`riskchat status`)."""

    SCHEMA: ClassVar[str] = "ServiceInfoQuery"


class ServiceInfo(Message):
    """A service instance's own account of itself, served for as long as it runs: which process on
    which host, since when, of which riskchat (two stacks on one robot id tell apart by these)."""

    SCHEMA: ClassVar[str] = "ServiceInfo"
    service: Identifier
    instance: Identifier
    host: Annotated[str, StringConstraints(min_length=1, max_length=255)] = Field(description="the host name (in a container: the container's)")
    pid: int = Field(ge=1)
    started: Finite = Field(ge=0, description="when the instance started serving, Unix seconds")
    version: Annotated[str, StringConstraints(max_length=64)] = Field(description="the installed riskchat distribution's version")
    stamp: Finite = Field(ge=0)


ALL_MESSAGES: tuple[type[Message], ...] = (
    TokenObservation,
    GestureInput,
    PlayRequest,
    Frame,
    Candidate,
    Utterance,
    CandidateSet,
    SimulationRequest,
    ProgramAssessment,
    SimulationResult,
    ScoredCandidate,
    Decision,
    ConfirmationRequest,
    ConfirmationAnswer,
    QuestionState,
    QuestionsQuery,
    QuestionList,
    AnswerReceipt,
    UtteranceEvent,
    LookAhead,
    BridgeCommand,
    BridgeAck,
    LedAck,
    Heartbeat,
    Telemetry,
    ServiceError,
    ServiceInfoQuery,
    ServiceInfo,
)

MESSAGES_BY_SCHEMA: dict[str, type[Message]] = {m.SCHEMA: m for m in ALL_MESSAGES}


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every message, keyed by schema name, with its version."""
    schemas = {}
    for model in ALL_MESSAGES:
        schema = model.model_json_schema()
        schema["x-riskchat-schema"] = model.SCHEMA
        schema["x-riskchat-version"] = model.VERSION
        schemas[model.SCHEMA] = schema
    return schemas
