"""Speculative pricing: the programs the dialog's look-ahead says EXECUTE would bring are priced
while the diver is still showing tokens, so that at EXECUTE most candidates are already priced.

Pure logic (no Zenoh). A program's assessment depends only on the program and the cost model
(the FOLLOW tracks are one table per model, not drawn per batch: tests price a program alone and
in a batch and compare), so a cached assessment is the one pricing it again would give, and a
decision taken from the cache is the decision taken without it. The cache is keyed by the tokens
themselves (a program's exact identity; its hash would add a SHA-256 a program and a collision
question for nothing).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Sequence

from shared.contract.messages import ProgramAssessment

Program = tuple[str, ...]

# Assessments kept. The look-ahead brings up to 64 programs a token (the dialog's K); what EXECUTE
# needs is the last look-ahead's, and a source's next utterance rarely repeats older ones. 4,096
# is the last look-ahead of 64 sources at K = 64: a few MB (an assessment holds its cost and its
# assessor values; the decision asks for no trajectory), about 20 objects each for the collector.
CACHE_ENTRIES = 4096
# Sources whose look-ahead waits to be priced (the dialog keeps 32 prefixes: services/dialog/prefixes.py);
# the oldest waiting source is dropped beyond this: its EXECUTE is then priced as before.
MAX_WAITING_SOURCES = 32


@dataclass
class PricedPrograms:
    """A bounded least-recently-used map of program -> assessment."""

    capacity: int = CACHE_ENTRIES
    _entries: OrderedDict[Program, ProgramAssessment] = field(default_factory=OrderedDict)

    def get(self, program: Program) -> ProgramAssessment | None:
        found = self._entries.get(program)
        if found is not None:
            self._entries.move_to_end(program)
        return found

    def __contains__(self, program: Program) -> bool:
        return program in self._entries

    def store(self, programs: Sequence[Program], assessments: Sequence[ProgramAssessment | None]) -> None:
        """Remember what was priced; an unpriced program (None, or an error) is not remembered."""
        for program, assessment in zip(programs, assessments):
            if assessment is None or assessment.cost is None:
                continue
            self._entries[program] = assessment
            self._entries.move_to_end(program)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)

    def __len__(self) -> int:
        return len(self._entries)


@dataclass
class Speculation:
    """Per source, the look-ahead programs not priced yet; and the priced ones."""

    priced: PricedPrograms = field(default_factory=PricedPrograms)
    _waiting: OrderedDict[str, list[Program]] = field(default_factory=OrderedDict)
    hits: int = 0  # candidates found priced at EXECUTE, and those priced then (for tests and a debugger)
    misses: int = 0

    def ahead(self, source: str, programs: Sequence[Sequence[str]], limit: int) -> None:
        """The source's newest look-ahead: its first `limit` programs (those the decision would
        price) replace whatever of its older look-ahead still waits."""
        wanted = [tuple(p) for p in programs[:limit]]
        self._waiting.pop(source, None)
        self._waiting[source] = [p for p in dict.fromkeys(wanted) if p not in self.priced]
        while len(self._waiting) > MAX_WAITING_SOURCES:
            self._waiting.popitem(last=False)

    def drop(self, source: str) -> None:
        """A DELETE, a new utterance or its EXECUTE: the source's waiting speculation goes."""
        self._waiting.pop(source, None)

    def next_batch(self) -> list[Program]:
        """What waits of the newest look-ahead, taken off the waiting list (priced once whatever
        comes): one batch, since a batch's fixed cost (~0.6 ms here) would be paid again per slice."""
        while self._waiting:
            _, programs = self._waiting.popitem(last=True)
            batch = [p for p in programs if p not in self.priced]
            if batch:
                return batch
        return []

    def waiting(self) -> int:
        return sum(len(programs) for programs in self._waiting.values())

    def price(self, programs: Sequence[Sequence[str]], price_now: Callable[[list[Program]], Sequence[ProgramAssessment | None]]) -> tuple[list[ProgramAssessment | None], int]:
        """Each program's assessment: from the cache, else from price_now (called once, with the
        missing ones, whose assessments are then cached); and how many came from the cache."""
        found = [self.priced.get(tuple(program)) for program in programs]
        missing = [index for index, assessment in enumerate(found) if assessment is None]
        self.hits += len(programs) - len(missing)
        self.misses += len(missing)
        if missing:
            wanted = [tuple(programs[i]) for i in missing]
            fresh = price_now(wanted)
            for index, assessment in zip(missing, fresh):
                found[index] = assessment
            self.priced.store(wanted, fresh)
        return found, len(programs) - len(missing)

    def speculate(self, price_now: Callable[[list[Program]], Sequence[ProgramAssessment | None]]) -> int:
        """Price the next batch of what waits (next_batch) into the cache; how many programs it held."""
        batch = self.next_batch()
        if batch:
            self.priced.store(batch, price_now(batch))
        return len(batch)
