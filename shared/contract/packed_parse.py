"""Parsing a packed batch of token ids into Programs in vectorised passes.

language.parse walks each program token by token in Python (about 26 us for a 12-command program
on this machine), four times the cost of pricing it. Here every grammar rule of language.parse is
one numpy test over the whole batch; a program that passes them all is built from a table of
Instructions, and one that fails any is handed to language.parse, which names the rule it broke.
So the fast path only ever accepts, and the error messages are the parser's own."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import compress
from typing import Sequence

import numpy as np

from shared.contract.language import ArgumentRule, Instruction, Language, Program, ProgramError

ABSENT = np.iinfo(np.intp).max  # the first position of a token a program does not hold


class RowTokens(Sequence[tuple[str, ...]]):
    """The token tuples of packed programs, each built when asked for: pricing the rows the fast path
    accepts needs none of them, only a rejected row's language.parse and a Program do."""

    def __init__(self, vocabulary: Sequence[str], ids: np.ndarray, offsets: np.ndarray):
        self.vocabulary, self.ids, self.offsets = vocabulary, ids, offsets

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, row):  # type: ignore[override]
        if not 0 <= row < len(self):
            raise IndexError(row)
        return tuple(map(self.vocabulary.__getitem__, self.ids[int(self.offsets[row]) : int(self.offsets[row + 1])].tolist()))


@dataclass(frozen=True)
class PackedPrograms:
    """A parsed batch as arrays: the rows the fast path accepted as indices into
    PackedParser.instructions, the others with language.parse's outcome. No Program is built."""

    tokens: Sequence[tuple[str, ...]]
    accepted: np.ndarray  # bool per row
    instruction_index: np.ndarray  # the accepted rows' instructions, row after row, into PackedParser.instructions
    command_counts: np.ndarray  # instructions of each accepted row, in row order
    slow: dict[int, Program | ProgramError]  # each rejected row's outcome

    @property
    def count(self) -> int:
        return len(self.tokens)


class PackedParser:
    """Programs from token ids into language.vocabulary, with language.parse's exact outcome."""

    def __init__(self, language: Language):
        self.language = language
        vocabulary = language.vocabulary
        size = len(vocabulary)
        specs = [language.commands.get(token) for token in vocabulary]
        self.is_command = np.array([spec is not None for spec in specs])
        self.takes_number = np.array([spec is not None and spec.argument is not ArgumentRule.NONE for spec in specs])
        self.needs_number = np.array([spec is not None and spec.argument is ArgumentRule.REQUIRED for spec in specs])
        self.is_number = np.array([token in language.numbers for token in vocabulary])
        self.is_execute = np.array([token == language.execute for token in vocabulary])
        number_value = np.array([language.numbers.get(token, 0) for token in vocabulary], dtype=np.int64)
        default = np.array([-1 if spec is None or spec.default_units is None else spec.default_units for spec in specs], dtype=np.int64)
        index = self.index = {token: i for i, token in enumerate(vocabulary)}
        self.requirements = [(index[spec.token], index[needed]) for spec in specs if spec is not None for needed in spec.requires_earlier]
        # One Instruction per (command, units), units -1 for none: shared by every program that uses it.
        self.unit_columns = int(max(number_value.max(), default.max())) + 2
        self.number_value, self.default = number_value, default
        self.instructions = [self._instruction(vocabulary[i], units - 1) for i in range(size) for units in range(self.unit_columns)]

    def _instruction(self, token: str, units: int) -> Instruction:
        if units < 0:
            return Instruction(token, None, 0.0)
        return Instruction(token, units, units * self.language.seconds_per_unit)

    def parse_tokens(self, programs: Sequence[Sequence[str]]) -> list[Program | ProgramError]:
        """parse() of token programs; one holding a token outside the vocabulary gets language.parse's error."""
        return self.programs(self.pack_tokens(programs))

    def pack_tokens(self, programs: Sequence[Sequence[str]]) -> PackedPrograms:
        """parse_arrays() of token programs; a row holding a token outside the vocabulary goes to language.parse."""
        tokens = [tuple(program) for program in programs]
        ids = np.fromiter((self.index.get(token, -1) for program in tokens for token in program), dtype=np.intp)
        offsets = np.zeros(len(tokens) + 1, dtype=np.intp)
        np.cumsum(np.fromiter(map(len, tokens), dtype=np.intp, count=len(tokens)), out=offsets[1:])
        return self.parse_arrays(ids, offsets, tokens)

    def parse(self, ids: np.ndarray, offsets: np.ndarray, tokens: list[tuple[str, ...]]) -> list[Program | ProgramError]:
        """A Program or the ProgramError of language.parse for each program ids[offsets[i]:offsets[i+1]]."""
        return self.programs(self.parse_arrays(ids, offsets, tokens))

    def parse_arrays(self, ids: np.ndarray, offsets: np.ndarray, tokens: Sequence[tuple[str, ...]] | None = None) -> PackedPrograms:
        """parse() as arrays: ids < 0 (a token outside the vocabulary) send their row to language.parse.
        tokens: each program's, else read from ids (into the vocabulary) for the rows that need them."""
        if tokens is None:
            tokens = RowTokens(self.language.vocabulary, ids, offsets)
        ids = ids.astype(np.intp)
        foreign = ids < 0
        has_foreign = bool(foreign.any())
        if has_foreign:
            ids = np.where(foreign, 0, ids)  # any id keeps the passes in bounds: the row is rejected below
        lengths = np.diff(offsets).astype(np.intp)
        n = len(lengths)
        program_of = np.repeat(np.arange(n), lengths)
        position = np.arange(len(ids)) - offsets[:-1].astype(np.intp)[program_of]
        last = position == lengths[program_of] - 1
        first = position == 0
        previous = np.where(first, 0, np.roll(ids, 1))
        following = np.where(last, 0, np.roll(ids, -1))
        number_ok = self.is_number[ids] & ~first & self.takes_number[previous]
        bad_token = ~(self.is_command[ids] | self.is_execute[ids] | number_ok)
        bad_token |= self.is_execute[ids] != last  # EXECUTE exactly at the end
        bad_token |= self.needs_number[ids] & (last | ~self.is_number[following])
        bad = np.bincount(program_of, weights=bad_token, minlength=n) > 0
        bad |= (lengths < 2) | (lengths > self.language.max_program_tokens)
        if has_foreign:
            bad |= np.bincount(program_of, weights=foreign, minlength=n) > 0
        for command, needed in self.requirements:
            at = self._first(ids, command, program_of, position, n)
            bad |= (at != ABSENT) & (self._first(ids, needed, program_of, position, n) > at)
        return self._build(ids, program_of, following, bad, tokens)

    @staticmethod
    def _first(ids: np.ndarray, token: int, program_of: np.ndarray, position: np.ndarray, n: int) -> np.ndarray:
        """Each program's first position of `token`; ABSENT where it has none."""
        first = np.full(n, ABSENT)
        where = ids == token
        np.minimum.at(first, program_of[where], position[where])
        return first

    def _build(self, ids, program_of, following, bad, tokens) -> PackedPrograms:
        accepted = ~bad
        commands = self.is_command[ids] & accepted[program_of]
        units = np.where(self.is_number[following], self.number_value[following], self.default[ids])
        instruction_index = (ids * self.unit_columns + units + 1)[commands]
        command_counts = np.bincount(program_of[commands], minlength=len(bad))[accepted]
        slow = {row: self._slow(tokens[row]) for row in np.flatnonzero(bad).tolist()}
        return PackedPrograms(tokens, accepted, instruction_index, command_counts, slow)

    def programs(self, packed: PackedPrograms) -> list[Program | ProgramError]:
        """The Program (or language.parse's ProgramError) of each row of a parsed batch."""
        picked = tuple(map(self.instructions.__getitem__, packed.instruction_index.tolist()))
        ends = np.cumsum(packed.command_counts).tolist()
        built = [Program(picked[start:end], row_tokens)
                 for start, end, row_tokens in zip([0, *ends[:-1]], ends, compress(packed.tokens, packed.accepted.tolist()))]
        if not packed.slow:
            return built  # type: ignore[return-value]
        slow, accepted = packed.slow, iter(built)
        return [slow[row] if row in slow else next(accepted) for row in range(packed.count)]

    def _slow(self, tokens: tuple[str, ...]) -> Program | ProgramError:
        try:
            return self.language.parse(tokens)
        except ProgramError as exc:
            return exc
