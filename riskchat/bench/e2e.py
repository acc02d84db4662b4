"""`riskchat bench e2e`: from the EXECUTE put to the Decision's arrival, over the bus and in process.

Cases: programs of 6, 14 and 40 tokens typed (keyboard), 14 tokens in the gesture and fiducial
modalities and 14 typed tokens with a FOLLOW; each over the bus with the tokens paced as an operator
enters them (PACE_S apart: a diver's ~0.3 s a token, scaled down 30x but not zero, so that work done
while tokens arrive can happen) and unpaced (all tokens put back to back, then EXECUTE). Over the
bus the whole stack runs as processes (2 simulator workers); the clock starts just before the
EXECUTE put and stops when the Decision sample reaches our callback. In process, the same chain
is timed on the same programs twice: whole (riskchat.chain.InProcessChain.decide: decode, price,
decide after EXECUTE) and as entered (riskchat.chain.AsEntered: the tokens before EXECUTE fed one by
one, looked ahead and priced ahead when paced, as the services do; timed from EXECUTE, the work it
leaves; unpaced, the tokens' own work too, which a burst leaves queued before EXECUTE). What the bus adds is the bus figure minus the as-entered one. The messages' own stamps
split the bus figure into dialog, decision and delivery.

JSON: `bus` / `in_process` -> "6" / "14" / "40" -> p50_ms, p99_ms, mean_ms, n for the default case
(keyboard, paced, no FOLLOW); `cases` lists every case with its modality, pacing and FOLLOW.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

LENGTHS = (6, 14, 40)
MODALITIES = ("keyboard", "gesture", "fiducial")
# The goals at 14 tokens, paced, over the bus: p50 and p99, what the bus adds at p50, and the
# unpaced p50.
TARGET_P50_MS, TARGET_P99_MS, TARGET_ADDED_MS, TARGET_UNPACED_P50_MS = 5.0, 20.0, 2.0, 10.0
REFERENCE_LENGTH = 14  # Table I's program 2: the targets and the overhead ratio are taken here
PACE_S = 0.01  # a diver's ~0.3 s a token (docs/study.md's programming times), scaled down 30x

# Instructions a program is assembled from: (command, takes a number).
_WITH_NUMBER = ("FORWARD", "LEFT", "RIGHT", "DOWN", "MOVIE", "SWIMCIRCLE")
_ALONE = ("PICTURE", "GPSFIX", "GPSBEARING", "STOP", "SURFACE")
_ALL_NUMBERS = tuple(str(n) for n in range(1, 10))


@dataclass(frozen=True)
class Case:
    modality: str
    tokens: int
    paced: bool
    follow: bool = False

    @property
    def name(self) -> str:
        return f"{self.modality}-{self.tokens}-{'paced' if self.paced else 'unpaced'}{'-follow' if self.follow else ''}"

    @property
    def default(self) -> bool:
        return self.modality == "keyboard" and self.paced and not self.follow


def default_cases(lengths: Sequence[int] = LENGTHS) -> list[Case]:
    """Every length typed and paced; at 14 tokens every modality paced and unpaced, and FOLLOW."""
    cases = [Case("keyboard", n, True) for n in lengths]
    if REFERENCE_LENGTH in lengths:
        cases += [Case(m, REFERENCE_LENGTH, True) for m in MODALITIES if m != "keyboard"]
        cases += [Case("keyboard", REFERENCE_LENGTH, True, follow=True)]
        cases += [Case(m, REFERENCE_LENGTH, False) for m in MODALITIES]
    return cases


def consistent_program(length: int, rng: np.random.Generator, numbers: Sequence[str] = _ALL_NUMBERS, follow: bool = False) -> list[str]:
    """A consistent program of exactly `length` tokens (EXECUTE included); `numbers`: the arguments
    the modality can express; `follow`: it starts TUNETRACKER FOLLOW n."""
    if length < (5 if follow else 2):
        raise ValueError("a program needs a command and EXECUTE (a FOLLOW one its tracker, FOLLOW and a number too)")
    tokens: list[str] = ["TUNETRACKER", "FOLLOW", str(rng.choice(numbers))] if follow else []
    while len(tokens) < length - 1:
        room = length - 1 - len(tokens)
        if room >= 2 and rng.random() < 0.7:
            tokens += [str(rng.choice(_WITH_NUMBER)), str(rng.choice(numbers))]
        else:
            tokens.append(str(rng.choice(_ALONE)))
    return tokens + ["EXECUTE"]


def expressible_numbers(modality: str) -> tuple[str, ...]:
    """The numbers the modality can produce (gestures have sectors for 3, 6 and 9 only)."""
    from services.dialog.hmm import load_model

    channel = load_model().modality(modality)
    return tuple(n for n in _ALL_NUMBERS if channel.observable(n))


def _percentiles(samples_s: Sequence[float]) -> dict[str, float]:
    values = np.array(samples_s) * 1000.0
    return {"p50_ms": round(float(np.percentile(values, 50)), 3), "p99_ms": round(float(np.percentile(values, 99)), 3), "mean_ms": round(float(values.mean()), 3), "n": int(values.size)}


def _median_ms(samples_s: Sequence[float]) -> float:
    return round(float(np.median(samples_s)) * 1000.0, 3)


class CollectionClock:
    """The garbage collector's pauses (gc.callbacks), to tell which slow samples had one inside."""

    def __init__(self) -> None:
        self.pauses: list[tuple[float, float, int]] = []  # (start, end, generation), perf_counter seconds
        self._started = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = time.perf_counter()
        else:
            self.pauses.append((self._started, time.perf_counter(), int(info["generation"])))

    def within(self, start: float, end: float) -> float:
        """Seconds of collection between start and end."""
        return sum(e - s for s, e, _ in self.pauses if s >= start and e <= end)


def _gc_summary(clock: CollectionClock, windows: list[tuple[float, float, float]]) -> dict:
    """How much of the slowest 1% of the samples the collector accounts for, and how much of them
    this process was not running at all (wall minus its CPU time: other processes had the cores)."""
    durations = np.array([e - s for s, e, _ in windows])
    slow = [w for w, d in zip(windows, durations) if d >= np.percentile(durations, 99)]
    in_slow = [clock.within(s, e) for s, e, _ in slow]
    descheduled = [max(0.0, (e - s) - cpu) for s, e, cpu in slow]
    median_descheduled = float(np.median([max(0.0, (e - s) - cpu) for s, e, cpu in windows]))
    pauses = np.array([e - s for s, e, _ in clock.pauses]) * 1000.0
    return {"collections": len(clock.pauses), "full_collections": sum(g == 2 for _, _, g in clock.pauses),
            "pause_max_ms": round(float(pauses.max()), 3) if pauses.size else 0.0, "pause_total_ms": round(float(pauses.sum()), 3),
            "slowest_1pct": len(slow), "slowest_1pct_with_a_collection": sum(t > 0 for t in in_slow),
            "slowest_1pct_collection_ms": round(float(sum(in_slow)) * 1000.0, 3),
            "slowest_1pct_wall_ms": round(float(sum(e - s for s, e, _ in slow)) * 1000.0, 3),
            "slowest_1pct_not_running_ms": round(sum(descheduled) * 1000.0, 3), "median_not_running_ms": round(median_descheduled * 1000.0, 3)}


def bench_in_process(programs: dict[Case, list[list[str]]], warmup: int) -> tuple[dict, dict]:
    """InProcessChain.decide on every case's programs (pacing makes no difference in process: the
    chain decodes the whole utterance); also decode, price and decide timed apart, and the
    collector's pauses inside the slowest samples (after gc.freeze(), as the services start)."""
    import gc

    from riskchat.chain import InProcessChain

    chain = InProcessChain.build()
    gc.freeze()
    clock = CollectionClock()
    gc.callbacks.append(clock)
    totals, parts = {}, {}
    try:
        for case, batch in programs.items():
            clock.pauses.clear()  # each case's collections only
            totals[case], parts[case] = _in_process_case(chain, case, batch, warmup, clock)
    finally:
        gc.callbacks.remove(clock)
    return totals, parts


def _in_process_case(chain, case: Case, batch: list[list[str]], warmup: int, clock: CollectionClock) -> tuple[dict, dict]:
    from riskchat.chain import AsEntered

    entered = AsEntered(chain)
    for tokens in batch[:warmup]:
        chain.decide(tokens, case.modality)
        entered.enter(tokens[:-1], case.modality, look_ahead=case.paced)
        entered.execute()
    total, decode_s, price_s, decide_s, as_entered, windows = [], [], [], [], [], []
    for tokens in batch[warmup:]:
        started, cpu_started = time.perf_counter(), time.process_time()
        chain.decide(tokens, case.modality)
        windows.append((started, time.perf_counter(), time.process_time() - cpu_started))
        total.append(windows[-1][1] - started)
        # The same three steps one by one, to say where the time goes.
        t0 = time.perf_counter()
        candidate_set = chain.candidate_set(tokens, case.modality)
        t1 = time.perf_counter()
        assessments = chain.price(candidate_set)
        t2 = time.perf_counter()
        chain.engine.on_candidates(candidate_set, assessments)
        t3 = time.perf_counter()
        decode_s.append(t1 - t0)
        price_s.append(t2 - t1)
        decide_s.append(t3 - t2)
        # As the services do it: the tokens before EXECUTE fed one by one, looked ahead and priced
        # ahead when paced, then timed from EXECUTE, as the bus side is. Unpaced, the tokens are
        # timed too: put back to back, they reach the dialog all but together with EXECUTE, which
        # then waits for their work (their lattice layers) before its own.
        if case.paced:
            entered.enter(tokens[:-1], case.modality, look_ahead=True)
        t4 = time.perf_counter()
        if not case.paced:
            entered.enter(tokens[:-1], case.modality, look_ahead=False)
        entered.execute()
        as_entered.append(time.perf_counter() - t4)
    totals = {**_percentiles(total), "gc": _gc_summary(clock, windows), "as_entered": _percentiles(as_entered)}
    parts = {"decode": _median_ms(decode_s), "price": _median_ms(price_s), "decide": _median_ms(decide_s), "candidates": len(candidate_set.candidates)}
    print(f"  in process, {case.name}: p50 {totals['p50_ms']:.2f} ms (as entered, from EXECUTE: {totals['as_entered']['p50_ms']:.2f} ms)", file=sys.stderr)
    return totals, parts


def _stack_args() -> argparse.Namespace:
    # What running_stack and service_extras read; the bridge runs fast so executions never queue.
    return argparse.Namespace(robot_id=f"bench-{uuid.uuid4().hex[:6]}", policy=None, assessors=None, time_scale=1000.0)


def _timed_utterance(speaker, tokens: list[str], pace_s: float, timeout: float) -> tuple[float, float, float, float]:
    """(total, dialog, decision, delivery) seconds of one utterance whose EXECUTE is put now."""
    from shared.contract.codec import decode
    from shared.contract.messages import Decision

    decisions_inbox = speaker.decisions.inbox
    speaker.say(tokens[:-1], pause_s=pace_s)
    # Everything already waiting (a probe's decision) is not this utterance's.
    while decisions_inbox.poll() is not None:
        pass
    started_wall = time.time()
    speaker.say(tokens[-1:])
    deadline = time.monotonic() + timeout
    while True:
        delivery = decisions_inbox.get(max(0.0, deadline - time.monotonic()))
        if delivery is None:
            raise RuntimeError(f"no Decision within {timeout:.0f} s for a {len(tokens)}-token program")
        decision = decode(delivery.payload, Decision)
        if decision.stamp >= started_wall:
            break
    candidate_set = speaker.await_candidates(timeout)
    if candidate_set is None or candidate_set.utterance.utterance_id != decision.utterance_id:
        raise RuntimeError("the candidate set of the timed utterance did not arrive")
    return (
        delivery.received_at - started_wall,
        candidate_set.stamp - started_wall,  # dialog: its inbox, assembling, decoding
        decision.stamp - candidate_set.stamp,  # decision: candidates over the bus, pricing, policy
        delivery.received_at - decision.stamp,  # the Decision's publication and delivery
    )


def bench_bus(programs: dict[Case, list[list[str]]], warmup: int, workers: int, pace_s: float, log_dir: Path | None,
              timeout: float = 10.0) -> tuple[dict, dict]:
    """Latency from the EXECUTE put to the Decision's arrival, with the stack as processes."""
    from riskchat.operator.client import Speaker
    from riskchat.stack.processes import default_log_dir, free_loopback_port
    from riskchat.stack.up import running_stack
    from riskchat.study.run import wait_until_deciding
    from services.decision.policy import load_policy_config
    from shared.runtime.profiles import load_profile

    profile = load_profile("local")
    listen = [f"tcp/127.0.0.1:{free_loopback_port()}"]
    totals, parts = {}, {}
    with running_stack(_stack_args(), profile, listen, [], workers, log_dir or default_log_dir(), 60.0) as (bus, stack, elapsed):
        print(f"  stack ready in {elapsed:.1f} s ({len(stack.processes)} processes, {workers} simulator workers)", file=sys.stderr)
        wait_until_deciding(bus, load_policy_config().default)
        speakers = {}
        for case, batch in programs.items():
            if case.modality not in speakers:
                speakers[case.modality] = Speaker(bus, modality=case.modality, source=f"bench-{case.modality}-{uuid.uuid4().hex[:6]}")
                speakers[case.modality].wait_for_listeners()
            speaker, pace = speakers[case.modality], pace_s if case.paced else 0.0
            for tokens in batch[:warmup]:
                _timed_utterance(speaker, tokens, pace, timeout)
            measured = [_timed_utterance(speaker, tokens, pace, timeout) for tokens in batch[warmup:]]
            totals[case] = _percentiles([m[0] for m in measured])
            parts[case] = {"dialog": _median_ms([m[1] for m in measured]), "decision": _median_ms([m[2] for m in measured]), "delivery": _median_ms([m[3] for m in measured])}
            print(f"  bus, {case.name}: p50 {totals[case]['p50_ms']:.2f} ms, p99 {totals[case]['p99_ms']:.2f} ms", file=sys.stderr)
    return totals, parts


def _case_programs(cases: Sequence[Case], count: int, seed: int) -> dict[Case, list[list[str]]]:
    programs = {}
    for index, case in enumerate(cases):
        rng = np.random.default_rng([seed, index])
        numbers = expressible_numbers(case.modality)
        programs[case] = [consistent_program(case.tokens, rng, numbers, case.follow) for _ in range(count)]
    return programs


def _targets(cases: Sequence[Case], bus: dict, added: dict) -> dict:
    """The issue's goals at REFERENCE_LENGTH tokens, judged on every modality."""
    paced = [c for c in cases if c.tokens == REFERENCE_LENGTH and c.paced and not c.follow]
    unpaced = [c for c in cases if c.tokens == REFERENCE_LENGTH and not c.paced]
    return {
        "p50_ms": TARGET_P50_MS, "p99_ms": TARGET_P99_MS, "bus_added_ms_p50": TARGET_ADDED_MS, "unpaced_p50_ms": TARGET_UNPACED_P50_MS,
        "at_tokens": REFERENCE_LENGTH,
        "p50_met": {c.modality: bus[c]["p50_ms"] <= TARGET_P50_MS for c in paced},
        "p99_met": {c.modality: bus[c]["p99_ms"] <= TARGET_P99_MS for c in paced},
        "bus_added_met": {c.modality: added[c] <= TARGET_ADDED_MS for c in paced},
        "unpaced_p50_met": {c.modality: bus[c]["p50_ms"] <= TARGET_UNPACED_P50_MS for c in unpaced},
    }


def run_bench(utterances: int = 100, warmup: int = 10, workers: int = 2, seed: int = 5, lengths: Sequence[int] = LENGTHS,
              pace_s: float = PACE_S, log_dir: Path | None = None, cases: Sequence[Case] | None = None) -> dict:
    """Both sides in one run; the JSON of `riskchat bench e2e`."""
    if not pace_s > 0:
        raise ValueError("pace_s must be above 0 (the unpaced cases are measured anyway)")
    cases = list(cases or default_cases(lengths))
    programs = _case_programs(cases, utterances + warmup, seed)
    print(f"e2e: in process, {utterances} programs of each case", file=sys.stderr)
    in_process, in_process_parts = bench_in_process(programs, warmup)
    print(f"e2e: over the bus ({workers} simulator workers, paced {pace_s * 1000:g} ms a token)", file=sys.stderr)
    bus, bus_parts = bench_bus(programs, warmup, workers, pace_s, log_dir)
    # What the bus adds: against the in-process chain doing the same work after EXECUTE (as entered).
    added = {case: round(bus[case]["p50_ms"] - in_process[case]["as_entered"]["p50_ms"], 3) for case in cases}
    defaults = [c for c in cases if c.default]
    result: dict = {
        "bus": {str(c.tokens): bus[c] for c in defaults},
        "in_process": {str(c.tokens): in_process[c] for c in defaults},
        "bus_added_ms_p50": {str(c.tokens): added[c] for c in defaults},
        "breakdown_ms_p50": {"bus": {str(c.tokens): bus_parts[c] for c in defaults}, "in_process": {str(c.tokens): in_process_parts[c] for c in defaults}},
        "cases": [
            {"case": c.name, "modality": c.modality, "tokens": c.tokens, "paced": c.paced, "follow": c.follow,
             "bus": bus[c], "in_process": in_process[c], "bus_added_ms_p50": added[c], "bus_over_in_process_p50": round(bus[c]["p50_ms"] / in_process[c]["p50_ms"], 3),
             "bus_minus_whole_chain_ms_p50": round(bus[c]["p50_ms"] - in_process[c]["p50_ms"], 3),
             "breakdown_ms_p50": {"bus": bus_parts[c], "in_process": in_process_parts[c]}}
            for c in cases
        ],
        "utterances": utterances,
        "warmup": warmup,
        "workers": workers,
        "pace_s": pace_s,
        "modality": "keyboard",
        "pacing": "paced",
    }
    reference = str(REFERENCE_LENGTH)
    if reference in result["bus"]:
        result["overhead_ratio_p50"] = round(result["bus"][reference]["p50_ms"] / result["in_process"][reference]["p50_ms"], 3)
        result["targets"] = _targets(cases, bus, added)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="riskchat bench e2e with its knobs")
    parser.add_argument("--utterances", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--pace-s", type=float, default=PACE_S, help="seconds between tokens in the paced cases (above 0)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", default=None, help="comma-separated case names (e.g. keyboard-14-paced)")
    args = parser.parse_args(argv)
    cases = default_cases()
    if args.only:
        wanted = set(args.only.split(","))
        cases = [c for c in cases if c.name in wanted]
        if not cases:
            parser.error(f"no case named {args.only!r}; cases: {', '.join(c.name for c in default_cases())}")
    print(json.dumps(run_bench(args.utterances, args.warmup, args.workers, pace_s=args.pace_s, cases=cases)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
