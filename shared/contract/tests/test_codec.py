import math

import msgpack
import pytest
from hypothesis import given, settings, strategies as st

from shared.contract.codec import MAX_PAYLOAD_BYTES, CodecError, decode, decode_any, encode, encoding_for
from shared.contract.messages import (
    ALL_MESSAGES,
    AnswerReceipt,
    QuestionList,
    QuestionsQuery,
    QuestionState,
    UtteranceEvent,
    LookAhead,
    BridgeAck,
    BridgeCommand,
    Candidate,
    CandidateSet,
    ConfirmationAnswer,
    ConfirmationRequest,
    Decision,
    Frame,
    GestureInput,
    Heartbeat,
    Telemetry,
    LedAck,
    PlayRequest,
    ProgramAssessment,
    ScoredCandidate,
    ServiceError,
    ServiceInfo,
    ServiceInfoQuery,
    SimulationRequest,
    SimulationResult,
    TokenObservation,
    Utterance,
    program_hash,
)

PROGRAM = ("FORWARD", "3", "PICTURE", "EXECUTE")
UTTERANCE = Utterance(utterance_id="u1", source="kb", modality="keyboard", observed=PROGRAM, first_seq=0, last_seq=3, complete=True, started_at=1.0, ended_at=2.0)
SCORED = ScoredCandidate(tokens=PROGRAM, posterior=0.9, cost=1.5)
REQUEST = ConfirmationRequest(decision_id="d1", utterance_id="u1", program=PROGRAM, question="Execute?", costly_positions=(1,), alternatives=(SCORED,), stamp=2.0)
ANSWER = ConfirmationAnswer(question_id="d1", answer_id="kb.4", answer="YES", confidence=0.99, source="kb", seq=4, stamp=3.0)

EXAMPLES = {
    TokenObservation: TokenObservation(source="kb", seq=0, stamp=1.0, modality="fiducial", token="FORWARD", likelihood={"FORWARD": 0.9, "LEFT": 0.1}, frame=3),
    GestureInput: GestureInput(source="mouse", seq=1, stamp=1.0, angle_deg=15.0),
    PlayRequest: PlayRequest(request_id="p1", source="program1"),
    Frame: Frame(source="cam", index=0, stamp=1.0, image=b"\x89PNG..."),
    Candidate: Candidate(tokens=PROGRAM, log_joint=-1.2, posterior=0.7),
    Utterance: UTTERANCE,
    CandidateSet: CandidateSet(utterance=UTTERANCE, candidates=(Candidate(tokens=PROGRAM, log_joint=-0.1, posterior=0.9),), covered_mass=0.95, entropy=0.3, log_evidence=-0.1, observed_is_program=True, stamp=2.0),
    SimulationRequest: SimulationRequest.pack("r1", "user-study", (PROGRAM,)),
    ProgramAssessment: ProgramAssessment(assessors={"total_distance": 3.0}, cost=1.0, trajectory=((0.0, 0.0, 1.0),)),
    SimulationResult: SimulationResult(request_id="r1", worker_id="w1", assessor_set="user-study", count=1, cost=b"\x00" * 6 + b"\xf8\x7f", cost_risk=b"\x00" * 6 + b"\xf8\x7f", errors=((0, "x"),), elapsed_s=0.001),
    ScoredCandidate: SCORED,
    Decision: Decision(decision_id="d1", utterance_id="u1", action="confirm", reason="r", policy="calibrated", program=PROGRAM, posterior=0.9, cost=1.5, rho=1.7, threshold=1.0, candidates=(SCORED,), cost_known=True, stamp=2.0),
    ConfirmationRequest: REQUEST,
    ConfirmationAnswer: ANSWER,
    QuestionState: QuestionState(question_id="d1", utterance_id="u1", source="kb", status="answered", reason="YES from kb", revision=1, seq=2, instance="i1", ttl_s=60.0, request=REQUEST, answer=ANSWER, follow_up="d2", stamp=3.0),
    QuestionsQuery: QuestionsQuery(question_id="d1"),
    QuestionList: QuestionList(instance="i1", seq=2, questions=(QuestionState(question_id="d1", utterance_id="u1", source="kb", status="open", revision=0, seq=1, instance="i1", ttl_s=60.0, request=REQUEST, stamp=2.0),)),
    AnswerReceipt: AnswerReceipt(question_id="d1", answer_id="kb.4", accepted=False, refusal="expired", reason="no answer within 60 s", stamp=3.0),
    UtteranceEvent: UtteranceEvent(source="kb", kind="cleared", seq=5, discarded=3, stamp=3.0),
    LookAhead: LookAhead(source="kb", last_seq=12, programs=(("FORWARD", "3", "EXECUTE"), ("FORWARD", "6", "EXECUTE")), stamp=3.0),
    BridgeCommand: BridgeCommand(command_id="c1", decision_id="d1", robot_id="aqua2", counter=7, program=PROGRAM, program_hash=program_hash(PROGRAM), nonce="a" * 64, expires_at=10.0, signature="b" * 64),
    BridgeAck: BridgeAck(command_id="c1", decision_id="d1", stage="received", stamp=3.0),
    LedAck: LedAck(kind="token", text="FORWARD", ref="kb-0", stamp=1.0),
    Heartbeat: Heartbeat(source="tether-1", seq=3, stamp=1.0),
    Telemetry: Telemetry(state="executing", command_id="c1", progress=0.5, position=(1.0, 2.0, 3.0), stamp=1.0),
    ServiceError: ServiceError(service="dialog", instance="i1", key="rc/x/tokens", error="bad", payload_bytes=3, stamp=1.0),
    ServiceInfoQuery: ServiceInfoQuery(),
    ServiceInfo: ServiceInfo(service="dialog", instance="i1", host="vm", pid=812, started=1.0, version="0.1.0", stamp=2.0),
}


def test_every_message_has_an_example():
    assert set(EXAMPLES) == set(ALL_MESSAGES)


@pytest.mark.parametrize("model", ALL_MESSAGES, ids=lambda m: m.SCHEMA)
def test_round_trip(model):
    message = EXAMPLES[model]
    assert decode(encode(message), model) == message
    assert decode_any(encode(message)) == message
    assert encoding_for(model) == f"application/msgpack;{model.SCHEMA}@{model.VERSION}"


@pytest.mark.parametrize("model", ALL_MESSAGES, ids=lambda m: m.SCHEMA)
def test_messages_are_frozen(model):
    message = EXAMPLES[model]
    field = next(iter(type(message).model_fields), "stamp")  # a message without fields refuses a new one too
    with pytest.raises(Exception):
        setattr(message, field, None)


def _envelope(schema="TokenObservation", version=1, data=None):
    data = EXAMPLES[TokenObservation].model_dump() if data is None else data
    return msgpack.packb({"schema": schema, "version": version, "data": data})


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "not valid msgpack"),
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2, 3]), "not a riskchat envelope"),
        (_envelope(schema="Decision"), "is not TokenObservation"),
        (_envelope(version=2), "version 2 is not supported"),
        (_envelope(version=True), "version True is not supported"),
        (_envelope(version=1.0), "version 1.0 is not supported"),
        (_envelope(data={**EXAMPLES[TokenObservation].model_dump(), "extra": 1}), "extra"),
        (_envelope(data={**EXAMPLES[TokenObservation].model_dump(), "stamp": math.nan}), "stamp"),
        (_envelope(data={**EXAMPLES[TokenObservation].model_dump(), "seq": "3"}), "seq"),
        (_envelope(data={**EXAMPLES[TokenObservation].model_dump(), "token": "JUMP"}), "token: Input should be"),
        (_envelope(data={**EXAMPLES[TokenObservation].model_dump(), "likelihood": {"FORWARD": 1.5}}), "likelihood"),
        (msgpack.packb({"schema": "TokenObservation", "version": 1, "data": {}}) + b"\x00", "not valid msgpack"),
    ],
)
def test_bad_payloads_raise_one_typed_error(payload, reason):
    with pytest.raises(CodecError, match=reason):
        decode(payload, TokenObservation)


def test_oversized_payload_is_refused_before_parsing():
    with pytest.raises(CodecError, match="exceeds"):
        decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1), TokenObservation)


def test_bounded_lengths():
    with pytest.raises(Exception):
        Candidate(tokens=("FORWARD", "3") * 100, log_joint=-1.0, posterior=0.5)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_escape_as_another_error(data):
    try:
        decode(data, TokenObservation)
    except CodecError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_messages_decode_or_raise_codec_error(data):
    payload = bytearray(encode(EXAMPLES[Decision]))
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    try:
        decode(bytes(payload), Decision)
    except CodecError:
        pass


def test_the_json_view_of_a_message_writes_bytes_as_standard_base64():
    # `riskchat echo` and `riskchat export` print messages with it; an image is not UTF-8.
    import base64

    from shared.contract.codec import message_json

    image = b"\x89PNG\xff\xfe\x00"
    view = message_json(Frame(source="cam", index=0, stamp=1.0, image=image))
    assert base64.b64decode(view["image"]) == image and view["source"] == "cam"
