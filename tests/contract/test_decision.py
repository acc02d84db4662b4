"""decision as a real process: candidates in, priced on simulator workers, Decision out."""

import msgpack

from shared import paper
from shared.contract.messages import (
    AnswerReceipt,
    BridgeCommand,
    Candidate,
    CandidateSet,
    ConfirmationAnswer,
    Decision,
    QuestionList,
    QuestionsQuery,
    QuestionState,
    UtteranceEvent,
    ServiceError,
    Utterance,
    new_id,
    now,
    program_hash,
)
from shared.contract.codec import CodecError
from shared.contract.signing import load_command_key, verify
from tests.helpers import conformal_policies, expect_error, publish_when_heard, recv_matching, wait_for

PROGRAM_1 = paper.TABLE_I_PROGRAM_1
PROGRAM_2 = paper.TABLE_I_PROGRAM_2


def candidate_set(top, posterior=0.99, complete=True, alternatives=(), source="kb"):
    stamp = now()
    utterance = Utterance(utterance_id=new_id(), source=source, modality="keyboard", observed=top, first_seq=0, last_seq=len(top) - 1, complete=complete, started_at=stamp, ended_at=stamp)
    candidates = [Candidate(tokens=top, log_joint=-0.1, posterior=posterior)]
    candidates += [Candidate(tokens=t, log_joint=-5.0, posterior=p) for t, p in alternatives]
    return CandidateSet(utterance=utterance, candidates=tuple(candidates), covered_mass=sum(c.posterior for c in candidates), entropy=0.1, log_evidence=-0.1, observed_is_program=True, stamp=stamp)


def workers_seen(bus, count):
    return wait_for(lambda: len(bus.live(timeout=0.3, service="simulator")) >= count, 20)


def test_cheap_program_executes_with_a_signed_command(bus, start_service):
    start_service("simulator")
    start_service("decision")
    decisions = bus.subscription(bus.keys.decision, Decision)
    commands = bus.subscription(bus.keys.bridge_command, BridgeCommand)
    sent = candidate_set(PROGRAM_1)
    publish_when_heard(bus, bus.keys.candidates, sent)
    decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert decision.action == "execute" and decision.cost_known and decision.cost > 0
    assert decision.program == PROGRAM_1 and decision.rho is not None and decision.threshold is not None
    command = recv_matching(commands, lambda c: c.decision_id == decision.decision_id)
    assert command.program == PROGRAM_1 and command.program_hash == program_hash(PROGRAM_1)
    assert verify(command, load_command_key()[0])


def answer(question_id, yes=True, answer_id=None):
    return ConfirmationAnswer(question_id=question_id, answer_id=answer_id or new_id(), answer="YES" if yes else "NO", confidence=0.99, source="kb", seq=20, stamp=now())


def ask(bus, question_id, yes=True, answer_id=None) -> AnswerReceipt:
    """Answer by query, as every client does; the receipt is the reply."""
    replies = bus.query(bus.keys.confirm_answer, answer(question_id, yes, answer_id), AnswerReceipt, 5.0)
    assert len(replies) == 1 and isinstance(replies[0], AnswerReceipt), replies
    return replies[0]


def confirm_decision(bus, decisions, source="kb"):
    sent = candidate_set(PROGRAM_2, 0.98, alternatives=[(PROGRAM_1, 0.01)], source=source)
    publish_when_heard(bus, bus.keys.candidates, sent)
    first = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert first.action == "confirm"
    return sent, first


def test_costly_program_asks_and_a_yes_takes_the_decision_again(bus, start_service):
    start_service("simulator")
    start_service("decision")
    decisions = bus.subscription(bus.keys.decision, Decision)
    states = bus.subscription(bus.keys.confirm_state, QuestionState, history=True)
    sent, first = confirm_decision(bus, decisions)
    opened = recv_matching(states, lambda q: q.question_id == first.decision_id)
    assert opened.status == "open" and opened.source == "kb" and opened.ttl_s > 0
    assert opened.request.program == PROGRAM_2 and opened.request.assessors and opened.request.alternatives
    receipt = ask(bus, first.decision_id, answer_id="kb.once")
    assert receipt.accepted and receipt.decision.action == "execute" and receipt.decision.posterior > first.posterior and receipt.decision.round == 1
    answered = recv_matching(states, lambda q: q.question_id == first.decision_id and q.status != "open")
    assert answered.status == "answered" and answered.follow_up == receipt.decision.decision_id and answered.answer.answer_id == "kb.once"
    assert ask(bus, first.decision_id, answer_id="kb.once") == receipt, "a re-sent answer gets its first receipt"
    again = ask(bus, first.decision_id)
    assert not again.accepted and again.refusal == "answered"


def test_questions_are_served_to_late_joiners_and_superseded_by_their_source(bus, start_service):
    start_service("simulator")
    start_service("decision")
    decisions = bus.subscription(bus.keys.decision, Decision)
    _, first = confirm_decision(bus, decisions, source="diver")
    late = bus.subscription(bus.keys.confirm_state, QuestionState, history=True)  # joins after the question
    assert recv_matching(late, lambda q: q.question_id == first.decision_id and q.status == "open") is not None
    [listing] = bus.query(bus.keys.confirm_questions, QuestionsQuery(), QuestionList, 5.0)
    assert [q.question_id for q in listing.questions] == [first.decision_id]
    publish_when_heard(bus, bus.keys.dialog_utterance, UtteranceEvent(source="diver", kind="cleared", seq=20, discarded=3, stamp=now()))
    closed = recv_matching(late, lambda q: q.question_id == first.decision_id and q.status != "open")
    assert closed.status == "superseded" and "DELETE" in closed.reason
    refused = ask(bus, first.decision_id)
    assert not refused.accepted and refused.refusal == "superseded"
    [listing] = bus.query(bus.keys.confirm_questions, QuestionsQuery(), QuestionList, 5.0)
    assert listing.questions == ()


def test_a_question_left_open_by_a_killed_decision_service_is_withdrawn_by_the_next(bus, start_service, tmp_path):
    start_service("simulator")
    state_dir = str(tmp_path / "state")
    killed = start_service("decision", "--state-dir", state_dir)
    decisions = bus.subscription(bus.keys.decision, Decision)
    _, first = confirm_decision(bus, decisions)
    states = bus.subscription(bus.keys.confirm_state, QuestionState, history=True)
    assert recv_matching(states, lambda q: q.question_id == first.decision_id and q.status == "open") is not None
    killed.process.kill()
    killed.process.wait(10)
    start_service("decision", "--state-dir", state_dir)
    withdrawn = recv_matching(states, lambda q: q.question_id == first.decision_id and q.status == "withdrawn", timeout=20)
    assert withdrawn is not None and "restarted" in withdrawn.reason
    refused = ask(bus, first.decision_id)
    assert not refused.accepted and refused.refusal == "withdrawn"


def test_no_worker_means_cost_unknown_and_never_execute(bus, start_service):
    start_service("decision", "--pricing", "workers")  # the workers' path (a small batch is priced in the decision)
    decisions = bus.subscription(bus.keys.decision, Decision)
    commands = bus.subscription(bus.keys.bridge_command, BridgeCommand)
    sent = candidate_set(PROGRAM_1)
    publish_when_heard(bus, bus.keys.candidates, sent)
    decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert decision.action != "execute" and not decision.cost_known and "cost unknown" in decision.reason
    assert commands.recv(1.0) is None


def test_an_incomplete_utterance_is_never_executed(bus, start_service):
    start_service("simulator")
    start_service("decision")
    decisions = bus.subscription(bus.keys.decision, Decision)
    sent = candidate_set(PROGRAM_1, complete=False)
    publish_when_heard(bus, bus.keys.candidates, sent)
    decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert decision.action == "confirm" and "lost" in decision.reason


def test_a_silent_worker_shard_is_resent_to_the_live_one(bus, start_service):
    """A worker that takes the query and dies (here: never replies) must not leave costs unknown."""
    held: list = []
    silent = bus.session.declare_queryable(bus.keys.sim_worker("silent"), lambda query: held.append(query))
    token = bus.session.liveliness().declare_token(bus.keys.live("simulator", "silent"))
    try:
        start_service("simulator")
        start_service("decision", "--pricing", "workers")  # the workers' path (a small batch is priced in the decision)
        assert workers_seen(bus, 2)
        decisions = bus.subscription(bus.keys.decision, Decision)
        alternatives = [(PROGRAM_2, 0.004), (tuple("FORWARD 3 PICTURE LEFT 3 PICTURE UP GPSFIX EXECUTE".split()), 0.003)]
        sent = candidate_set(PROGRAM_1, 0.99, alternatives=alternatives)
        publish_when_heard(bus, bus.keys.candidates, sent)
        decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id, timeout=20)
        assert held, "the silent worker was never asked"
        assert decision.cost_known and all(c.cost is not None for c in decision.candidates)
        assert decision.action == "execute"
    finally:
        token.undeclare()
        silent.undeclare()


def test_malformed_input_gives_errors_and_decision_keeps_serving(bus, start_service):
    start_service("simulator")
    start_service("decision")
    errors = bus.subscription(bus.keys.errors, ServiceError)
    decisions = bus.subscription(bus.keys.decision, Decision)
    publisher = bus.publisher(bus.keys.candidates, CandidateSet)
    assert publisher.wait_for_subscribers(10)
    bus.put_raw(bus.keys.candidates, msgpack.packb({"schema": "CandidateSet", "version": CandidateSet.VERSION, "data": {"candidates": "x"}}))
    expect_error(errors, "decision", "invalid CandidateSet")
    bad = bus.start_query(bus.keys.confirm_answer, QuestionsQuery(), AnswerReceipt, 5.0).replies()
    assert len(bad) == 1 and isinstance(bad[0], CodecError), "the wrong message is refused in the reply too"
    expect_error(errors, "decision", "ConfirmationAnswer")
    refused = ask(bus, "nope")
    assert not refused.accepted and refused.refusal == "unknown"
    expect_error(errors, "decision", "refused (unknown)")
    sent = candidate_set(PROGRAM_1)
    publisher.put(sent)
    assert recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id) is not None


def test_the_service_can_plot_every_decision(bus, start_service, tmp_path):
    start_service("simulator")
    start_service("decision", "--plot-dir", str(tmp_path / "plots"))
    decisions = bus.subscription(bus.keys.decision, Decision)
    sent = candidate_set(PROGRAM_2, 0.9, alternatives=[(PROGRAM_1, 0.05)])
    publish_when_heard(bus, bus.keys.candidates, sent)
    decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert wait_for(lambda: any(decision.decision_id[:8] in p.name for p in (tmp_path / "plots").glob("*.png")), 10)
    png = next((tmp_path / "plots").glob("*.png")).read_bytes()
    assert png.startswith(b"\x89PNG")


def test_voi_asks_about_the_risky_token_and_a_no_runs_the_alternative_bound_to_its_question(bus, start_service):
    start_service("simulator")
    start_service("decision", "--policy", "voi")
    decisions = bus.subscription(bus.keys.decision, Decision)
    states = bus.subscription(bus.keys.confirm_state, QuestionState, history=True)
    commands = bus.subscription(bus.keys.bridge_command, BridgeCommand)
    risky, cheaper = ("FORWARD", "9", "EXECUTE"), ("FORWARD", "3", "EXECUTE")
    sent = candidate_set(risky, 0.6, alternatives=[(cheaper, 0.39)])
    publish_when_heard(bus, bus.keys.candidates, sent)
    first = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert first.action == "confirm" and first.policy == "voi"
    opened = recv_matching(states, lambda q: q.question_id == first.decision_id and q.status == "open")
    assert [(q.position, q.shown, q.alternative) for q in opened.request.asked] == [(1, "9", "3")]
    assert "9, not 3, after FORWARD" in opened.request.question
    receipt = ask(bus, first.decision_id, yes=False)  # NO: not 9, the alternative
    assert receipt.accepted and receipt.decision.program == cheaper and receipt.decision.action == "execute"
    command = recv_matching(commands, lambda c: c.decision_id == receipt.decision.decision_id)
    assert command.program == cheaper and verify(command, load_command_key()[0])


def test_conformal_offers_the_set_by_number_and_a_choice_runs_that_program_bound_to_its_question(bus, start_service, tmp_path):
    policies = conformal_policies(tmp_path, 0.8)  # a candidate is in the set when 1 - P <= 0.8
    start_service("simulator")
    start_service("decision", "--policy", "conformal", "--policy-config", str(policies))
    decisions = bus.subscription(bus.keys.decision, Decision)
    states = bus.subscription(bus.keys.confirm_state, QuestionState, history=True)
    commands = bus.subscription(bus.keys.bridge_command, BridgeCommand)
    nine, six = ("FORWARD", "9", "EXECUTE"), ("FORWARD", "6", "EXECUTE")
    sent = candidate_set(nine, 0.6, alternatives=[(six, 0.39)])
    publish_when_heard(bus, bus.keys.candidates, sent)
    first = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
    assert first.action == "confirm" and first.policy == "conformal"
    opened = recv_matching(states, lambda q: q.question_id == first.decision_id and q.status == "open")
    assert [o.tokens for o in opened.request.options] == [nine, six]
    assert "1: FORWARD 9 EXECUTE or 2: FORWARD 6 EXECUTE" in opened.request.question

    def choose(choice, answer_id):
        chosen = ConfirmationAnswer(question_id=first.decision_id, answer_id=answer_id, answer="YES", confidence=0.99, source="kb", seq=20, choice=choice, stamp=now())
        replies = bus.query(bus.keys.confirm_answer, chosen, AnswerReceipt, 5.0)
        assert len(replies) == 1
        return replies[0]

    refused = choose(3, new_id())  # not offered: refused, the question stays open
    assert not refused.accepted and refused.refusal == "bad_choice"
    receipt = choose(2, new_id())
    assert receipt.accepted and receipt.decision.program == six and receipt.decision.action == "execute"
    command = recv_matching(commands, lambda c: c.decision_id == receipt.decision.decision_id)
    assert command.program == six and verify(command, load_command_key()[0])
    answered = recv_matching(states, lambda q: q.question_id == first.decision_id and q.status == "answered")
    assert answered.answer.choice == 2 and answered.follow_up == receipt.decision.decision_id


class CountingWorker:
    """A simulator worker in the test's own session (real BatchPricer, real Zenoh queryable) that
    records every program it is asked to price."""

    def __init__(self, bus, worker_id="counting"):
        from services.simulator.service import answer as simulator_answer
        from shared.contract.codec import decode, encode
        from shared.contract.messages import SimulationRequest
        from shared.robot.pricing import BatchPricer

        self.asked: list[tuple[str, ...]] = []
        pricer = BatchPricer()

        def on_query(query):
            request = decode(query.payload.to_bytes(), SimulationRequest)
            self.asked += request.programs()
            query.reply(query.key_expr, encode(simulator_answer(pricer, request, worker_id)))
            query.drop()

        self.queryable = bus.session.declare_queryable(bus.keys.sim_worker(worker_id), on_query, complete=True)
        self.token = bus.session.liveliness().declare_token(bus.keys.live("simulator", worker_id))

    def close(self):
        self.token.undeclare()
        self.queryable.undeclare()


def test_the_look_ahead_is_priced_before_execute_and_its_costs_are_the_ones_pricing_gives(bus, start_service):
    from services.decision.pricing import TRAJECTORY_POINTS, decision_assessments
    from shared.contract.messages import LookAhead
    from shared.robot.pricing import BatchPricer

    worker = CountingWorker(bus)
    try:
        start_service("decision", "--pricing", "workers")  # every batch on the workers: the test sees what is priced when
        assert workers_seen(bus, 1)
        alternatives = [(PROGRAM_2, 0.004), (tuple("FORWARD 3 PICTURE LEFT 3 PICTURE UP GPSFIX EXECUTE".split()), 0.003)]
        sent = candidate_set(PROGRAM_1, 0.99, alternatives=alternatives)
        programs = tuple(c.tokens for c in sent.candidates)
        publish_when_heard(bus, bus.keys.dialog_ahead, LookAhead(source="kb", last_seq=len(PROGRAM_1) - 2, programs=programs, stamp=now()))
        assert wait_for(lambda: set(worker.asked) >= set(programs)), f"the look-ahead was not priced: {worker.asked}"
        asked_before = len(worker.asked)
        decisions = bus.subscription(bus.keys.decision, Decision)
        publish_when_heard(bus, bus.keys.candidates, sent)
        decision = recv_matching(decisions, lambda d: d.utterance_id == sent.utterance.utterance_id)
        assert decision.action == "execute" and decision.cost_known
        assert len(worker.asked) == asked_before, "candidates priced ahead were priced again at EXECUTE"
        fresh = decision_assessments(BatchPricer().price("user-study", programs, trajectory_points=TRAJECTORY_POINTS))
        assert [c.cost for c in decision.candidates] == [a.cost for a in fresh]
        # A program the look-ahead did not bring is priced at EXECUTE, and only that one.
        other = candidate_set(PROGRAM_1, 0.9, alternatives=[(("RIGHT", "6", "EXECUTE"), 0.05)])
        publish_when_heard(bus, bus.keys.candidates, other)
        assert recv_matching(decisions, lambda d: d.utterance_id == other.utterance.utterance_id).cost_known
        assert worker.asked[asked_before:] == [("RIGHT", "6", "EXECUTE")]
    finally:
        worker.close()
