"""Decision service: prices each CandidateSet on the simulator workers, applies the policy, runs the
confirmation loop and sends signed commands for accepted programs only."""

from __future__ import annotations

import gc
import argparse
import os
import time
from pathlib import Path
from typing import Sequence

from services.decision.commands import UnacknowledgedCommands
from services.decision.engine import DecisionEngine, DecisionSettings, Outcome
from services.decision.policy import load_calibration, load_policy_config, make_policy
from services.decision.pricing import TRAJECTORY_POINTS, PricingRoute, decision_assessments, programs_to_price, unknown_cost_report
from services.decision.speculation import Speculation
from services.decision.questions import OpenQuestionFile, QuestionBook
from services.decision.workers import WorkerPool
from shared.robot.pricing import BatchPricer
from shared.contract.messages import (
    AnswerReceipt,
    BridgeAck,
    BridgeCommand,
    CandidateSet,
    ConfirmationAnswer,
    Decision,
    LookAhead,
    ProgramAssessment,
    QuestionList,
    QuestionsQuery,
    QuestionState,
    UtteranceEvent,
    now,
)
from shared.runtime.service import ServiceRuntime, run_service
from shared.contract.signing import DEV_KEY_DIR, CommandCounter, load_command_key, new_nonce, sign

COMMAND_RETRY_S = 0.25
EXPIRY_CHECK_S = 0.1
STATE_HISTORY = 64  # question transitions and decisions kept for clients that join late


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", default=os.environ.get("RISKCHAT_POLICY"), help="decision policy (default: the configuration's)")
    parser.add_argument("--assessors", default=os.environ.get("RISKCHAT_ASSESSORS"), help="assessor set: user-study or field")
    parser.add_argument("--policy-config", default=None, help="policy configuration file")
    parser.add_argument("--command-key", default=os.environ.get("RISKCHAT_COMMAND_KEY"), help="file with the command signing key (hex)")
    parser.add_argument("--plot-dir", type=Path, default=None, help="write the Safety-Likelihood graph of every decision here (PNG)")
    parser.add_argument("--question-ttl", type=float, default=os.environ.get("RISKCHAT_QUESTION_TTL_S"), help="seconds an unanswered question stays open (default: decision.toml)")
    parser.add_argument("--pricing", choices=("route", "workers"), default=os.environ.get("RISKCHAT_PRICING", "route"),
                        help="route: a batch is priced here when data/pricing_route.toml's measurement says that is faster; workers: always on the simulator workers")
    parser.add_argument("--state-dir", type=Path, default=Path(os.environ.get("RISKCHAT_STATE_DIR", DEV_KEY_DIR / "state")), help="where the open questions are kept across restarts")


class CommandSender:
    """Sends a signed command and re-sends it until the bridge acknowledges it or it expires."""

    def __init__(self, runtime: ServiceRuntime):
        self.runtime = runtime
        self.unacknowledged = UnacknowledgedCommands()

    def send(self, command: BridgeCommand) -> None:
        self.unacknowledged.add(command)
        self.runtime.publish(self.runtime.keys.bridge_command, command)

    def on_ack(self, ack: BridgeAck) -> None:
        self.unacknowledged.acknowledge(ack.command_id)

    def retry(self) -> None:
        due, expired = self.unacknowledged.sweep(now())
        for command in expired:
            self.runtime.report_error(self.runtime.keys.bridge_command, f"command {command.command_id} for decision {command.decision_id} expired unacknowledged")
        for command in due:
            self.runtime.publish(self.runtime.keys.bridge_command, command)


class QuestionDesk:
    """The questions' side of the service: publishes every transition as state, serves the current
    states, takes answers by query and keeps the open ones on disk for the next instance."""

    def __init__(self, runtime: ServiceRuntime, engine: DecisionEngine, state_file: OpenQuestionFile):
        self.runtime = runtime
        self.engine = engine
        self.state_file = state_file
        runtime.bus.publisher(runtime.keys.confirm_state, QuestionState, history=STATE_HISTORY)

    def adopt_previous(self) -> None:
        """Questions a previous instance left open are withdrawn: nobody can answer them now."""
        try:
            left_open = self.state_file.load()
        except (ValueError, OSError) as exc:
            self.runtime.report_error("state", f"open questions file {self.state_file.path} unreadable ({exc}); removed")
            self.state_file.path.unlink(missing_ok=True)
            left_open = []
        self.publish(self.engine.book.adopt_withdrawn(left_open, "withdrawn: the decision service restarted"))

    def publish(self, transitions: Sequence[QuestionState]) -> None:
        """The open questions on disk (for the next instance to withdraw), then each transition on
        the state key (served: the advanced publisher's history): nobody hears of a state a
        successor would not know."""
        if not transitions:
            return
        try:
            self.state_file.save(self.engine.book.open_states())
        except OSError as exc:  # the dialog goes on; a restart then cannot withdraw what is open now
            self.runtime.report_error("state", f"open questions not saved to {self.state_file.path}: {exc}")
        for state in transitions:
            self.runtime.publish(self.runtime.keys.confirm_state, state)
            self.runtime.log.info("question", extra={"question": state.question_id, "status": state.status, "reason": state.reason})

    def on_questions(self, query: QuestionsQuery) -> QuestionList:
        book = self.engine.book
        if query.question_id is None:
            states = book.open_states()
        else:
            found = book.state_of(query.question_id)
            states = [found] if found is not None else []
        return QuestionList(instance=book.instance, seq=book.seq, questions=tuple(states))

    def expire(self) -> None:
        self.publish(self.engine.expire(time.monotonic()))

    def withdraw_all(self) -> None:
        self.publish(self.engine.book.withdraw_all("withdrawn: the decision service stopped"))


class DecisionService:
    """Prices each CandidateSet, applies the engine, and publishes what the engine decides: the
    questions' states, the decision, and a signed command for an accepted program."""

    def __init__(self, runtime: ServiceRuntime, engine: DecisionEngine, key: bytes, state_dir: Path, plot_dir: Path | None = None,
                 route: PricingRoute | None = None):
        self.runtime = runtime
        self.engine = engine
        self.settings = engine.settings
        self.key = key
        self.plot_dir = plot_dir
        keys = runtime.keys
        self.pool = WorkerPool(runtime.bus)
        self.route = route  # None: every batch goes to the workers
        self.pricer = BatchPricer()
        self.speculation = Speculation()
        if route is not None:
            self.pricer.model(self.settings.assessor_set)  # built at start (FOLLOW's track table), not at the first decision
        self.sender = CommandSender(runtime)
        self.desk = QuestionDesk(runtime, engine, OpenQuestionFile(state_dir / f"decision-{keys.robot}-questions.json"))
        # Each command's counter is on disk before the command is sent: the bridge refuses any counter not above the last it accepted.
        self.counter = CommandCounter(state_dir / f"decision-{keys.robot}-command-counter")
        runtime.bus.publisher(keys.decision, Decision, history=STATE_HISTORY)

    def on_candidates(self, candidate_set: CandidateSet) -> None:
        self.publish(self.engine.on_candidates(candidate_set, self.price(candidate_set), time.monotonic()))

    def price(self, candidate_set: CandidateSet) -> list[ProgramAssessment | None]:
        """The candidates' assessments as the decision weighs them: those priced ahead from the
        cache, the others now."""
        utterance = candidate_set.utterance
        self.speculation.drop(utterance.source)  # EXECUTE came: what still waits of its look-ahead is moot
        programs = programs_to_price(candidate_set, self.settings.price_top)
        if not programs:
            return []
        started = time.perf_counter()
        where: list[str] = []

        def price_now(missing: list[tuple[str, ...]]) -> list[ProgramAssessment | None]:
            assessments, where[:] = self.price_now(missing, utterance.utterance_id)
            return assessments

        assessments, ahead = self.speculation.price(programs, price_now)
        self.runtime.log.info("priced", extra={"utterance": utterance.utterance_id, "programs": len(programs), "priced_ahead": ahead,
                                               "workers": where, "elapsed_s": round(time.perf_counter() - started, 4)})
        return decision_assessments(assessments)  # a FOLLOW weighed by its risk measure

    def price_now(self, programs: list[tuple[str, ...]], utterance_id: str | None) -> tuple[list[ProgramAssessment | None], list[str]]:
        """The assessments (None: unpriced) and where they were priced: in this process when
        data/pricing_route.toml's measurement says that is faster, else on the workers."""
        if self.route is not None and self.route.in_process_is_cheaper(programs):
            return list(self.pricer.price(self.settings.assessor_set, programs, trajectory_points=TRAJECTORY_POINTS)), ["in-process"]
        outcome = self.pool.price(programs, self.settings.assessor_set, self.settings.pricing_timeout_s, TRAJECTORY_POINTS)
        if outcome.resent_shards:
            self.runtime.log.info("shards resent", extra={"utterance": utterance_id, "resent_shards": outcome.resent_shards})
        report = unknown_cost_report(outcome.assessments, self.pool.alive())
        if report is not None:
            self.runtime.report_error(self.runtime.keys.candidates if utterance_id else self.runtime.keys.dialog_ahead, report)
        return list(outcome.assessments), list(outcome.workers_used)

    def on_look_ahead(self, look_ahead: LookAhead) -> None:
        self.speculation.ahead(look_ahead.source, look_ahead.programs, self.settings.price_top)

    def speculate(self) -> float | None:
        """Between messages, price the newest look-ahead's programs still waiting, where the
        measured route says it is cheapest (64 plain ones here ~1 ms; FOLLOW-heavy ones go to the
        workers): a message arriving meanwhile waits at most that long, and is most often the same
        utterance's EXECUTE, whose candidates are the ones being priced."""
        if not self.runtime.inbox.empty():
            return 0.0
        if not self.speculation.speculate(lambda batch: self.price_now(batch, None)[0]):
            return None
        return 0.0 if self.speculation.waiting() else None

    def on_answer(self, answer: ConfirmationAnswer) -> AnswerReceipt:
        outcome, receipt = self.engine.on_answer(answer, time.monotonic())
        if not receipt.accepted:
            self.runtime.report_error(self.runtime.keys.confirm_answer, f"answer {answer.answer} to question {answer.question_id} refused ({receipt.refusal}): {receipt.reason}")
        self.publish(outcome)
        return receipt

    def on_utterance_event(self, event: UtteranceEvent) -> None:
        self.speculation.drop(event.source)  # a DELETE or a new utterance: its look-ahead is stale
        self.desk.publish(self.engine.on_utterance_event(event))

    def publish(self, outcome: Outcome) -> None:
        # The decision first (what the operator waits for: the questions' disk write is an fsync);
        # then the questions' states, on disk before they are announced; a command last: it never
        # goes out while the question it answers still reads open, to the successor or to anyone
        # asking (queries are served after this handler).
        decision = outcome.decision
        keys = self.runtime.keys
        if decision is not None:
            self.runtime.publish(keys.decision, decision)
        self.desk.publish(outcome.transitions)
        if outcome.command is not None:
            self.sender.send(sign({**outcome.command, "robot_id": keys.robot, "counter": self.counter.next(), "nonce": new_nonce()}, self.key))
        if decision is None:
            return
        if self.plot_dir is not None:
            from services.decision.plots import safety_likelihood_plot

            safety_likelihood_plot(decision, self.engine.policy, self.plot_dir / f"{decision.stamp:.3f}-{decision.action}-{decision.decision_id[:8]}.png")
        self.runtime.log.info("decision", extra={"action": decision.action, "utterance": decision.utterance_id, "posterior": decision.posterior, "cost": decision.cost, "rho": decision.rho})


def build(runtime: ServiceRuntime) -> None:
    args = runtime.args
    settings = DecisionSettings.load(assessor_set=args.assessors, question_ttl_s=args.question_ttl)
    policy = make_policy(args.policy, load_policy_config(args.policy_config), load_calibration(settings.assessor_set))
    key, _ = load_command_key(args.command_key)
    book = QuestionBook(instance=runtime.instance, ttl_s=settings.question_ttl_s, max_open=settings.max_open_questions)
    route = PricingRoute.load() if args.pricing == "route" else None
    service = DecisionService(runtime, DecisionEngine(policy, settings, book), key, args.state_dir, args.plot_dir, route)
    keys, desk, sender = runtime.keys, service.desk, service.sender
    desk.adopt_previous()
    runtime.on(keys.candidates, CandidateSet, service.on_candidates)
    runtime.on(keys.dialog_utterance, UtteranceEvent, service.on_utterance_event)
    runtime.on(keys.dialog_ahead, LookAhead, service.on_look_ahead)
    runtime.on_query(keys.confirm_answer, ConfirmationAnswer, service.on_answer)
    runtime.on_query(keys.confirm_questions, QuestionsQuery, desk.on_questions)
    runtime.on(keys.bridge_ack, BridgeAck, sender.on_ack)
    runtime.every(COMMAND_RETRY_S, sender.retry)
    runtime.every(EXPIRY_CHECK_S, desk.expire)
    runtime.at_stop(desk.withdraw_all)
    runtime.background(service.speculate)
    gc.freeze()  # what start-up built (model, tables, modules) is never garbage: kept out of every later collection


def main(argv: Sequence[str] | None = None) -> int:
    return run_service("decision", "Decision service: decide execute, confirm or reject; run the confirmation loop.", build, argv, configure)
