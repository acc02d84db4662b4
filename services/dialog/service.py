"""Dialog service: assembles utterances from tokens and publishes the K most likely consistent
programs with exact posteriors. YES/NO are not its business: the robot bridge binds them to the
question its screen shows; nor is a number marker that chooses an option of its source's open
multiple choice (it follows the decision's question states, served with history, for that)."""

from __future__ import annotations

import gc
import argparse
import time
from pathlib import Path
from typing import Sequence

from services.dialog.assembler import Accepted, Cleared, Completed, TokenRefused, UtteranceAssembler
from services.dialog.candidates import candidate_set
from services.dialog.prefixes import PrefixDecoders
from services.dialog.hmm import DialogModel, load_model
from services.dialog.settings import DialogSettings
from shared.contract.keys import Keys
from shared.contract.language import load_language
from shared.contract.messages import CandidateSet, LookAhead, QuestionState, TokenObservation, UtteranceEvent, now
from shared.runtime.service import InputError, ServiceRuntime, run_service

CANDIDATE_HISTORY = 16  # candidate sets kept for clients that join late (`say` fetches its own)
EXPIRY_CHECK_S = 1.0  # idle sources are forgotten, and what was discarded is reported, this often


def token_source(keys: Keys, observation: TokenObservation, key: str) -> str:
    """The source of a token: its key's role (the publisher's credentials') and the id it names
    (Keys.token_source); InputError when the key is not a token key or the id is not one."""
    try:
        return keys.token_source(key, observation.source)
    except ValueError as exc:
        raise InputError(f"token #{observation.seq}: {exc}") from None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="dialog model file (default: the shipped model)")
    parser.add_argument("-k", type=int, default=None, help="candidates per utterance (default: dialog.toml)")


class DialogService:
    """Feeds every token to the assembler and publishes what each completed utterance decodes to."""

    def __init__(self, runtime: ServiceRuntime, settings: DialogSettings, model: DialogModel, k: int):
        self.runtime = runtime
        self.settings = settings
        self.model = model
        self.k = k
        self.assembler = UtteranceAssembler(load_language(), settings.limits)
        self.prefixes = PrefixDecoders(model, k, settings.target_mass)

    def on_token(self, observation: TokenObservation, key: str) -> None:
        source = token_source(self.runtime.keys, observation, key)
        try:
            event = self.assembler.feed(observation, source, time.monotonic())
        except TokenRefused as exc:
            if not self.assembler.pending(source):
                self.prefixes.drop(source)  # the utterance was discarded
            raise InputError(str(exc)) from None
        if isinstance(event, Accepted):
            if event.started:
                self.prefixes.started(source, observation)
            else:
                self.prefixes.advanced(source, observation)
        if isinstance(event, Completed):
            self.publish_candidates(event)
        elif isinstance(event, Cleared):
            self.prefixes.drop(source)
            self.runtime.publish(self.runtime.keys.dialog_utterance, UtteranceEvent(source=source, kind="cleared", seq=event.observation.seq, discarded=event.discarded, stamp=now()))
            self.runtime.log.info("utterance cleared", extra={"source": source, "discarded": event.discarded})
        elif isinstance(event, Accepted) and event.started:
            self.runtime.publish(self.runtime.keys.dialog_utterance, UtteranceEvent(source=source, kind="started", seq=observation.seq, discarded=0, stamp=now()))

    def on_question_state(self, state: QuestionState) -> None:
        self.assembler.on_question(state, time.monotonic())

    def publish_candidates(self, completed: Completed) -> None:
        utterance = completed.utterance
        decoding = self.prefixes.completed(utterance.source, completed.observations, utterance.modality)
        self.runtime.publish(self.runtime.keys.candidates, candidate_set(utterance, decoding))
        self.runtime.log.info("utterance", extra={"observed": " ".join(utterance.observed), "candidates": len(decoding.candidates), "complete": utterance.complete,
                                                  "decoded_ahead": self.prefixes.looked_ahead, "from_prefix": self.prefixes.incremental, "whole": self.prefixes.whole})

    def look_ahead(self) -> float | None:
        """Between tokens, decode an utterance in progress as if EXECUTE came next (PrefixDecoders)
        and publish its programs for the decision to price ahead: only when no message waits, so a
        burst of tokens is never delayed by it."""
        if not self.runtime.inbox.empty():
            return 0.0
        ahead = self.prefixes.look_ahead()
        if ahead is None:
            return None
        if ahead.programs:
            self.runtime.publish(self.runtime.keys.dialog_ahead, LookAhead(source=ahead.source, last_seq=ahead.last_seq, programs=ahead.programs, stamp=now()))
        return 0.0 if ahead.more else None

    def forget_idle(self) -> None:
        """Idle sources go; utterances in progress that the bounds discarded are reported, at most
        once a tick (a flood of sources gives one report a second, not one per source)."""
        self.assembler.expire(time.monotonic())
        discarded = self.assembler.take_discarded()
        if discarded.count:
            limits = self.settings.limits
            self.runtime.report_error(
                self.runtime.keys.tokens_all,
                f"{discarded.count} utterance(s) in progress discarded ({discarded.tokens} tokens; bounds: {limits.max_sources} sources, "
                f"{limits.max_pending_tokens} pending tokens, {limits.idle_s:g} s idle), e.g. {'; '.join(discarded.examples)}",
            )


def build(runtime: ServiceRuntime) -> None:
    settings = DialogSettings.load()
    model = load_model(Path(runtime.args.model) if runtime.args.model else None)
    dialog = DialogService(runtime, settings, model, runtime.args.k or settings.k)
    keys = runtime.keys
    runtime.bus.publisher(keys.candidates, CandidateSet, history=CANDIDATE_HISTORY)
    # Before the tokens: a question served at start-up is known before the first token is taken.
    runtime.on(keys.confirm_state, QuestionState, dialog.on_question_state, history=True)
    runtime.on(keys.tokens_all, TokenObservation, dialog.on_token, with_key=True)
    runtime.every(EXPIRY_CHECK_S, dialog.forget_idle)
    runtime.background(dialog.look_ahead)
    gc.freeze()  # what start-up built (model, tables, modules) is never garbage: kept out of every later collection


def main(argv: Sequence[str] | None = None) -> int:
    return run_service("dialog", "Dialog service: utterances to candidate programs with exact posteriors.", build, argv, configure)
